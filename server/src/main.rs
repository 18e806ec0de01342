//! `balltraj-server`: serves the predictor (the default, or `serve`), and hosts the trainer (`train`)
//! and the writer of models from a ball's physics alone (`physics-model`).
#![forbid(unsafe_code)]
use std::process::ExitCode;

use balltraj_server::{Config, Listeners, init_logging, serve, termination_signal};
use clap::{Parser, Subcommand};

/// Real-time ball flight prediction over gRPC (balltraj.v1.Predictor).
#[derive(Debug, Parser)]
#[command(
    name = "balltraj-server",
    version,
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Without a subcommand the server serves, with these flags.
    #[command(flatten)]
    serve: Config,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the predictor (the same as giving no subcommand).
    Serve(Config),
    /// Train a model from recorded or simulated flights and write it as a registry entry.
    Train(balltraj_server::train::TrainArgs),
    /// Write a registry entry for a ball from its physics alone (mass, size, drag, lift, bounce):
    /// no recordings, no training; it serves every method but seed.
    PhysicsModel(balltraj_server::train::physics_model::PhysicsModelArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let config = match cli.command {
        Some(Command::Serve(config)) => config,
        Some(Command::Train(args)) => return balltraj_server::train::run(args),
        Some(Command::PhysicsModel(args)) => {
            return balltraj_server::train::physics_model::run(args);
        }
        None => cli.serve,
    };
    run_server(config)
}

fn run_server(config: Config) -> ExitCode {
    init_logging(config.log_format);
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("balltraj-server: cannot start the tokio runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let outcome = runtime.block_on(async {
        let listeners = Listeners::bind(&config).await?;
        serve(config, listeners, termination_signal()).await
    });
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %e, "balltraj-server failed");
            eprintln!("balltraj-server: {e}");
            ExitCode::FAILURE
        }
    }
}
