//! Loopback benchmark of the whole service: the real server in-process on 127.0.0.1:0, one HTTP/2
//! connection and Track stream per court, simulated table-tennis flights paced at a fixed rate per
//! court. Reports end-to-end latency percentiles per point (from the moment the point is handed to
//! the client until its response arrives) and throughput; then sweeps the offered load until p99
//! passes 5 ms.
//!
//! `cargo bench -p balltraj-server --bench loopback -- [--seconds S] [--courts N] [--rate HZ]
//! [--registry DIR] [--no-sweep]`. Without `--registry` it serves a model built in code with the
//! trainer's default shape (12-64-64-3), so the MLP costs what a shipped one does.
#![forbid(unsafe_code)]

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

use balltraj_client::simulate::{SimulateOptions, simulate_flights};
use balltraj_client::{BalltrajClient, ConnectOptions};
use balltraj_predictor::Point;
use balltraj_predictor::model::{BallConstants, Mlp, Normalisation, SeedModel};
use balltraj_proto::v1::{self, track_response};
use balltraj_server::{Config, Listeners};
use hdrhistogram::Histogram;
use tokio::time::{Instant, MissedTickBehavior};

const BALL: &str = "table_tennis";

struct Args {
    seconds: f64,
    courts: usize,
    rate: f64,
    registry: Option<PathBuf>,
    sweep: bool,
}

fn parse_args() -> Args {
    let mut args = Args {
        seconds: 5.0,
        courts: 50,
        rate: 220.0,
        registry: None,
        sweep: true,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().unwrap_or_default();
        match a.as_str() {
            "--seconds" => args.seconds = value().parse().unwrap_or(args.seconds),
            "--courts" => args.courts = value().parse().unwrap_or(args.courts),
            "--rate" => args.rate = value().parse().unwrap_or(args.rate),
            "--registry" => args.registry = Some(PathBuf::from(value())),
            "--no-sweep" => args.sweep = false,
            _ => {} // cargo bench passes --bench
        }
    }
    args
}

/// A model of the trainer's default shape with deterministic weights (not a model to ship).
fn bench_model() -> SeedModel {
    let constants = BallConstants {
        c_y2: -0.6,
        c_z3: -8.0,
    };
    let norm = Normalisation {
        mean: vec![0.0; 3],
        std: vec![1.0; 3],
    };
    let mut mlp = Mlp::constant_output(&[64, 64], [0.0, 0.0, 0.0]);
    // Non-zero last layer so that the whole network is evaluated, small so outputs stay near 0.
    if let Some(last) = mlp.weights.last_mut() {
        last.iter_mut()
            .enumerate()
            .for_each(|(i, w)| *w = ((i % 7) as f64 - 3.0) * 1e-4);
    }
    let mut model = SeedModel::for_tests(BALL, constants, norm, mlp);
    model.version = "bench".to_owned();
    model
}

#[derive(Default)]
struct Report {
    sent: u64,
    predictions: u64,
    errors: u64,
    latency_us: Option<Histogram<u64>>,
    compute_us: Option<Histogram<u64>>,
}

fn histogram() -> Histogram<u64> {
    // 1 us .. 60 s, 3 significant digits; the bounds are constants, so this cannot fail.
    Histogram::new_with_bounds(1, 60_000_000, 3).expect("valid histogram bounds")
}

impl Report {
    fn merge(&mut self, other: Report) {
        self.sent += other.sent;
        self.predictions += other.predictions;
        self.errors += other.errors;
        for (mine, theirs) in [
            (&mut self.latency_us, other.latency_us),
            (&mut self.compute_us, other.compute_us),
        ] {
            if let Some(h) = theirs {
                match mine {
                    Some(m) => {
                        let _ = m.add(&h);
                    }
                    None => *mine = Some(h),
                }
            }
        }
    }
}

/// One court: streams flights (cycling) at `rate` points per second for `seconds`.
async fn court(
    endpoint: String,
    court_id: usize,
    flights: std::sync::Arc<Vec<Vec<Point>>>,
    rate: f64,
    seconds: f64,
) -> Report {
    let mut latency = histogram();
    let mut compute = histogram();
    let mut report = Report::default();
    let Ok(mut client) = BalltrajClient::connect(&endpoint, ConnectOptions::default()).await else {
        eprintln!("court {court_id}: cannot connect");
        return report;
    };
    let Ok((tx, mut rx)) = client.track().await else {
        eprintln!("court {court_id}: cannot open a stream");
        return report;
    };
    let court_name = format!("court{court_id}");
    let mut interval = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
    interval.set_missed_tick_behavior(MissedTickBehavior::Burst);
    let stop_at = Instant::now() + Duration::from_secs_f64(seconds);
    let mut scheduled: VecDeque<Instant> = VecDeque::with_capacity(1024);
    let (mut flight, mut index, mut trajectory) = (court_id % flights.len(), 0usize, 0u64);
    let mut seq = 0u64;
    let mut sending = true;
    loop {
        tokio::select! {
            tick = interval.tick(), if sending => {
                if tick >= stop_at {
                    sending = false;
                    if scheduled.is_empty() { break; }
                    continue;
                }
                let points = &flights[flight];
                let p = &points[index];
                let first = index == 0;
                let last = index + 1 == points.len();
                let request = v1::TrackRequest {
                    court_id: court_name.clone(),
                    trajectory_id: format!("f{trajectory}"),
                    ball_type: if first { BALL.to_owned() } else { String::new() },
                    point: Some(v1::Point { t: p.t, x: p.x, y: p.y, z: p.z }),
                    seq,
                    end: last,
                    ..Default::default()
                };
                // Latency counts from the actual send: tokio's timer fires up to a millisecond after
                // `tick`, which is the pacing's error, not the server's.
                let _ = tick;
                scheduled.push_back(Instant::now());
                seq += 1;
                if tx.send(request).await.is_err() { break; }
                report.sent += 1;
                if last {
                    index = 0;
                    trajectory += 1;
                    flight = (flight + 1) % flights.len();
                } else {
                    index += 1;
                }
            }
            response = rx.next() => {
                let Some(Ok(response)) = response else { break };
                let Some(sent_at) = scheduled.pop_front() else { break };
                let _ = latency.record(sent_at.elapsed().as_micros().max(1) as u64);
                match response.result {
                    Some(track_response::Result::Prediction(p)) => {
                        report.predictions += 1;
                        let _ = compute.record(u64::from(p.compute_us).max(1));
                    }
                    _ => report.errors += 1,
                }
                if !sending && scheduled.is_empty() { break; }
            }
        }
    }
    report.latency_us = Some(latency);
    report.compute_us = Some(compute);
    report
}

async fn run(
    endpoint: &str,
    flights: &std::sync::Arc<Vec<Vec<Point>>>,
    courts: usize,
    rate: f64,
    seconds: f64,
) -> Report {
    let started = Instant::now();
    let tasks: Vec<_> = (0..courts)
        .map(|c| {
            tokio::spawn(court(
                endpoint.to_owned(),
                c,
                flights.clone(),
                rate,
                seconds,
            ))
        })
        .collect();
    let mut total = Report::default();
    for t in tasks {
        if let Ok(r) = t.await {
            total.merge(r);
        }
    }
    let wall = started.elapsed().as_secs_f64();
    let h = total.latency_us.clone().unwrap_or_else(histogram);
    let c = total.compute_us.clone().unwrap_or_else(histogram);
    println!(
        "courts {courts:>3} x {rate:>6.0} pt/s offered {:>7.0} pt/s | achieved {:>7.0} pt/s | latency us p50 {:>6} p90 {:>6} p99 {:>6} p99.9 {:>6} max {:>7} | server compute us p50 {:>4} p99 {:>5} | errors {}",
        courts as f64 * rate,
        h.len() as f64 / wall,
        h.value_at_quantile(0.50),
        h.value_at_quantile(0.90),
        h.value_at_quantile(0.99),
        h.value_at_quantile(0.999),
        h.max(),
        c.value_at_quantile(0.50),
        c.value_at_quantile(0.99),
        total.errors,
    );
    total
}

/// The predictor alone, one thread, no gRPC: microseconds per streamed update (warm start carried),
/// the floor under the end-to-end latency and the ceiling on throughput per core.
fn predictor_baseline(registry: &std::path::Path, flights: &[Vec<Point>]) {
    let Ok(scan) = balltraj_server::Registry::load(registry) else {
        println!("predictor baseline: registry does not load");
        return;
    };
    let Ok(model) = scan.registry.resolve(BALL, "") else {
        println!("predictor baseline: no {BALL} model");
        return;
    };
    let opts = balltraj_predictor::PredictOptions::default();
    let mut out = balltraj_predictor::Prediction::default();
    let mut per_update = histogram();
    let started = std::time::Instant::now();
    let mut updates = 0u64;
    // Cost by trajectory length so far: [1, 16), [16, 32), [32, 64), [64, 128), [128, ..).
    let mut by_len = [(0u64, 0.0f64); 5];
    for f in flights {
        let mut warm = balltraj_predictor::WarmStart::default();
        for n in 1..=f.len() {
            let t0 = std::time::Instant::now();
            let _ = balltraj_predictor::predict(model, &f[..n], &opts, &mut warm, &mut out);
            let us = t0.elapsed().as_secs_f64() * 1e6;
            let _ = per_update.record(us.max(1.0) as u64);
            let bucket = match n {
                0..16 => 0,
                16..32 => 1,
                32..64 => 2,
                64..128 => 3,
                _ => 4,
            };
            by_len[bucket].0 += 1;
            by_len[bucket].1 += us;
            updates += 1;
        }
    }
    let means: Vec<String> = ["<16", "16-31", "32-63", "64-127", ">=128"]
        .iter()
        .zip(by_len)
        .map(|(label, (n, us))| {
            format!("{label}: {:.0} us", if n > 0 { us / n as f64 } else { 0.0 })
        })
        .collect();
    println!(
        "predictor alone, mean cost by points so far: {}",
        means.join(", ")
    );
    let wall = started.elapsed().as_secs_f64();
    println!(
        "predictor alone: {updates} updates, mean {:.1} us/update ({:.0} updates/s on one core), p50 {} us p99 {} us",
        wall * 1e6 / updates as f64,
        updates as f64 / wall,
        per_update.value_at_quantile(0.5),
        per_update.value_at_quantile(0.99),
    );
}

fn main() {
    let args = parse_args();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    runtime.block_on(async move {
        let tmp = tempfile::tempdir().expect("tempdir");
        let registry = match &args.registry {
            Some(r) => r.clone(),
            None => {
                let model = bench_model();
                let dir = tmp.path().join(BALL).join(&model.version);
                std::fs::create_dir_all(&dir).expect("model dir");
                let (toml, weights) = model.to_parts().expect("encode bench model");
                std::fs::write(dir.join("model.toml"), toml).expect("write");
                std::fs::write(dir.join("weights.safetensors"), weights).expect("write");
                tmp.path().to_owned()
            }
        };
        let mut opts = SimulateOptions::clean(BALL, 64, 1);
        opts.rate_hz = 220.0;
        opts.noise_mm = 1.0;
        let flights: Vec<Vec<Point>> = simulate_flights(&opts)
            .expect("simulate")
            .into_iter()
            .map(|f| f.points)
            .filter(|p| p.len() >= 2)
            .collect();
        let mean_len = flights.iter().map(Vec::len).sum::<usize>() as f64 / flights.len() as f64;
        println!(
            "{} simulated {BALL} flights, {mean_len:.0} points each on average; registry {}",
            flights.len(),
            registry.display()
        );
        predictor_baseline(&registry, &flights);
        let flights = std::sync::Arc::new(flights);

        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let endpoint = format!("http://{}", grpc.local_addr().expect("addr"));
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let mut config = Config::with_registry(&registry);
        config.max_streams = 10_000;
        let server = tokio::spawn(balltraj_server::serve(
            config,
            Listeners {
                grpc,
                metrics: None,
            },
            async {
                let _ = stop_rx.await;
            },
        ));

        // Warm-up (connections, allocator, caches), not reported.
        run(&endpoint, &flights, 4, 220.0, 1.0).await;
        println!(
            "--- target: {} courts x {} points/s",
            args.courts, args.rate
        );
        run(&endpoint, &flights, args.courts, args.rate, args.seconds).await;
        if args.sweep {
            println!("--- sweep: offered load up, until p99 > 5 ms or the server falls behind");
            let mut best = 0.0f64;
            for total in [
                1000.0, 2000.0, 3000.0, 4000.0, 6000.0, 8000.0, 11_000.0, 15_000.0, 20_000.0,
                30_000.0, 40_000.0,
            ] {
                let rate = total / args.courts as f64;
                let r = run(&endpoint, &flights, args.courts, rate, args.seconds).await;
                let h = r.latency_us.unwrap_or_else(histogram);
                let achieved = h.len() as f64 / args.seconds;
                let p99 = h.value_at_quantile(0.99);
                if p99 > 5000 || achieved < 0.9 * total {
                    break;
                }
                best = best.max(achieved);
            }
            println!("--- highest throughput with p99 <= 5 ms: {best:.0} points/s");
        }
        let _ = stop_tx.send(());
        let _ = server.await;
    });
}
