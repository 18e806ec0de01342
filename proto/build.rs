//! Compiles `balltraj/v1/predictor.proto` with protox (pure Rust, no system `protoc`) and generates the
//! tonic stubs into OUT_DIR, keeping the encoded file descriptor set for gRPC reflection.
use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "balltraj/v1/predictor.proto";
    println!("cargo:rerun-if-changed={proto}");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptors = protox::compile([proto], ["."])?;
    let descriptor_path = out_dir.join("balltraj_descriptor.bin");
    std::fs::write(&descriptor_path, descriptors.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .skip_protoc_run()
        .file_descriptor_set_path(&descriptor_path)
        .compile_fds(descriptors)?;
    Ok(())
}
