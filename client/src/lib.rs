//! balltraj-client: the typed gRPC client, recording readers, replay, accuracy metrics, plots and the
//! simulator of realistic flights.
#![forbid(unsafe_code)]

pub mod accuracy;
pub mod bounce_crossing;
pub mod bounce_map;
pub mod bounce_surface;
pub mod calibrate_auto;
pub mod client;
pub mod crossing;
pub mod intercept_score;
pub mod one_shot;
pub mod plot;
pub mod rebound_correction;
pub mod rebound_spread;
pub mod recording;
pub mod replay;
pub mod served_cv;
pub mod simulate;

pub use client::{
    BalltrajClient, ClientError, ConnectOptions, TrackSender, TrackStream, TrajectorySpec,
};
