//! Memory per open trajectory: what one session of the service holds, for capacity planning
//! (`--max-sessions`, `--max-sessions-per-court`, the pod's memory limit).
//!
//! `cargo bench -p balltraj-server --bench session_memory -- [--registry models] [--sessions 1000]
//! [--points 20,100,400]`: for every ball type of the registry, `--sessions` trajectories are
//! opened on one stream's sessions (`StreamSessions`, exactly as a Track stream holds them, server
//! defaults: auto, 5 ms samples, 2 s horizon, the bounce on where the model has one) and each is
//! given its first N points of a simulated flight of that ball (200 Hz, 2 mm noise; shorter
//! flights give what they have). A counting global allocator measures the bytes still allocated
//! after the sessions are fed, less those allocated before: bytes per open trajectory. `--rate HZ`
//! (default 200) sets the flights' frame rate: at 2000 Hz a flight is long enough to reach the
//! per-trajectory point limit (`--points 4096`), the most one trajectory can hold. Session expiry is
//! off. Nothing here is timed.
use std::alloc::System;
use std::path::PathBuf;
use std::sync::Arc;

use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_proto::v1;
use balltraj_server::metrics::Metrics;
use balltraj_server::session::{SessionCounter, SessionSettings, StreamSessions};
use balltraj_server::{Config, Registry, RegistryHandle};
use prost::bytes::BytesMut;
use stats_alloc::{INSTRUMENTED_SYSTEM, StatsAlloc};
use tokio::time::Instant;

#[global_allocator]
static GLOBAL: &StatsAlloc<System> = &INSTRUMENTED_SYSTEM;

struct Args {
    registry: PathBuf,
    sessions: usize,
    points: Vec<usize>,
    rate_hz: f64,
}

fn parse_args() -> Args {
    let mut args = Args {
        registry: PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../models")),
        sessions: 1000,
        points: vec![20, 100, 400],
        rate_hz: 200.0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || {
            it.next().unwrap_or_else(|| {
                eprintln!("session_memory: {a} needs a value");
                std::process::exit(2)
            })
        };
        match a.as_str() {
            "--registry" => args.registry = PathBuf::from(value()),
            "--sessions" => {
                args.sessions = value().parse().unwrap_or_else(|e| {
                    eprintln!("session_memory: --sessions: {e}");
                    std::process::exit(2)
                })
            }
            "--points" => {
                args.points = value()
                    .split(',')
                    .map(|p| p.parse())
                    .collect::<Result<_, _>>()
                    .unwrap_or_else(|e| {
                        eprintln!("session_memory: --points: {e}");
                        std::process::exit(2)
                    })
            }
            "--rate" => {
                args.rate_hz = value().parse().unwrap_or_else(|e| {
                    eprintln!("session_memory: --rate: {e}");
                    std::process::exit(2)
                })
            }
            // cargo bench passes --bench.
            "--bench" => {}
            other => {
                eprintln!(
                    "session_memory: unknown argument {other} (--registry DIR, --sessions N, --points N,N,..., --rate HZ)"
                );
                std::process::exit(2)
            }
        }
    }
    args
}

/// Live bytes now (allocated less deallocated since the start).
fn live() -> i64 {
    let s = GLOBAL.stats();
    s.bytes_allocated as i64 - s.bytes_deallocated as i64 + s.bytes_reallocated as i64
}

fn main() {
    let args = parse_args();
    if args.sessions == 0
        || args.points.contains(&0)
        || !(args.rate_hz.is_finite() && (1.0..=100_000.0).contains(&args.rate_hz))
    {
        eprintln!(
            "session_memory: --sessions and every --points must be at least 1, --rate within 1-100000 Hz"
        );
        std::process::exit(2);
    }
    let scan = Registry::load(&args.registry).unwrap_or_else(|e| {
        eprintln!("session_memory: {e}");
        std::process::exit(2)
    });
    let balls: Vec<String> = scan
        .registry
        .models()
        .filter(|(newest, _)| *newest)
        .map(|(_, m)| m.model.ball_type.clone())
        .collect();
    let registry = RegistryHandle::new(args.registry.clone(), scan.registry);
    let mut config = Config::with_registry(args.registry.clone());
    // No expiry: the first trajectories must not idle out while the last are fed.
    config.session_idle = std::time::Duration::ZERO;
    let settings = Arc::new(SessionSettings::from(&config));
    println!(
        "bytes held per open trajectory ({} trajectories on one stream, {} Hz flights; server defaults: method {:?}, --max-points-per-trajectory {}):",
        args.sessions, args.rate_hz, config.default_method, config.max_points_per_trajectory
    );
    for ball in &balls {
        let opts = SimulateOptions {
            noise_mm: 2.0,
            drop_prob: 0.01,
            after_contact_s: Some(3.0),
            rate_hz: args.rate_hz,
            ..SimulateOptions::clean(ball, 16, 7)
        };
        let flights = simulate_flights(&opts).unwrap_or_else(|e| {
            eprintln!("session_memory: {ball}: {e}");
            std::process::exit(2)
        });
        for &n in &args.points {
            let counter = Arc::new(SessionCounter::new(args.sessions));
            let metrics = Arc::new(Metrics::new());
            let mut out = BytesMut::with_capacity(1 << 16);
            let before = live();
            let mut sessions = StreamSessions::new(settings.clone(), counter, metrics);
            let (mut points, mut errors) = (0usize, 0usize);
            for i in 0..args.sessions {
                let flight = &flights[i % flights.len()];
                for (k, p) in flight.points.iter().take(n).enumerate() {
                    let req = v1::TrackRequest {
                        // At most 200 trajectories per court (the per-court limit is 256).
                        court_id: format!("court-{}", i / 200),
                        trajectory_id: format!("t{i}"),
                        ball_type: if k == 0 { ball.clone() } else { String::new() },
                        point: Some(v1::Point {
                            t: p.t,
                            x: p.x,
                            y: p.y,
                            z: p.z,
                        }),
                        seq: k as u64,
                        ..Default::default()
                    };
                    match sessions.handle(&req, &registry, Instant::now(), &mut out) {
                        Ok(_) => points += 1,
                        Err(_) => errors += 1,
                    }
                    out.clear();
                }
            }
            let held = live() - before;
            let open = sessions.len();
            drop(sessions);
            let mean_points = points as f64 / open.max(1) as f64;
            println!(
                "  {ball:<12} first {n:>4} points (mean {mean_points:>6.1} answered): {:>8.1} KiB per trajectory ({open} open, {errors} points refused; {:.1} MiB held)",
                held as f64 / open.max(1) as f64 / 1024.0,
                held as f64 / (1 << 20) as f64
            );
        }
    }
}
