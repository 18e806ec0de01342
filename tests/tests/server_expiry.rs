//! Session expiry end to end under tokio's paused clock: a trajectory idle longer than
//! `--session-idle` is dropped and a later point is told so; activity restarts the idle clock;
//! `--session-idle 0` turns expiry off.
use std::time::Duration;

use balltraj_proto::v1::{self, ErrorCode};
use balltraj_tests::*;

/// One request and its response on an open stream.
async fn ask(
    tx: &balltraj_client::TrackSender,
    rx: &mut balltraj_client::TrackStream,
    req: v1::TrackRequest,
) -> v1::TrackResponse {
    let seq = req.seq;
    tx.send(req).await.expect("send");
    let r = rx.next().await.expect("stream open").expect("no status");
    assert_eq!(r.seq, seq);
    r
}

fn later(trajectory: &str, seq: u64, p: &balltraj_predictor::Point) -> v1::TrackRequest {
    let mut r = point_request("c", trajectory, seq, wire(p));
    r.ball_type.clear();
    r
}

#[tokio::test(start_paused = true)]
async fn idle_trajectories_expire_and_activity_keeps_them_open() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |c| {
        c.session_idle = Duration::from_secs(10)
    })
    .await;
    let mut client = server.client().await;
    let (tx, mut rx) = client.track().await.expect("track");
    let f = typical_flight(8, 0);

    prediction(&ask(&tx, &mut rx, point_request("c", "kept", 0, wire(&f[0]))).await);
    prediction(&ask(&tx, &mut rx, point_request("c", "idle", 1, wire(&f[0]))).await);
    // 6 s, a point for `kept`, 6 s more: `kept` was idle 6 s, `idle` 12 s.
    tokio::time::advance(Duration::from_secs(6)).await;
    prediction(&ask(&tx, &mut rx, later("kept", 2, &f[1])).await);
    tokio::time::advance(Duration::from_secs(6)).await;
    prediction(&ask(&tx, &mut rx, later("kept", 3, &f[2])).await);
    let r = ask(&tx, &mut rx, later("idle", 4, &f[1])).await;
    let (code, message) = point_error(&r);
    assert_eq!(code, ErrorCode::TrajectoryExpired);
    assert!(message.contains("`idle` expired"), "{message}");
    // Expired stays expired (the id is not silently reopened), and is distinct from ENDED.
    assert_eq!(
        point_error(&ask(&tx, &mut rx, point_request("c", "idle", 5, wire(&f[0]))).await).0,
        ErrorCode::TrajectoryExpired
    );

    // An idle stream's sessions are swept without any request arriving: the gauge drops to 0.
    tokio::time::advance(Duration::from_secs(11)).await;
    let text = server.metrics_text().await;
    for line in [
        "balltraj_active_sessions 0",
        "balltraj_sessions_closed_total{reason=\"expired\"} 2",
    ] {
        assert!(
            text.lines().any(|l| l == line),
            "missing `{line}` in\n{text}"
        );
    }
    let r = ask(&tx, &mut rx, later("kept", 6, &f[3])).await;
    assert_eq!(point_error(&r).0, ErrorCode::TrajectoryExpired);
    drop(tx);
    assert!(
        rx.next().await.is_none(),
        "stream ends cleanly once the client closes"
    );
    server.stop().await.expect("clean stop");
}

#[tokio::test(start_paused = true)]
async fn session_idle_zero_never_expires() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |c| c.session_idle = Duration::ZERO).await;
    let mut client = server.client().await;
    let (tx, mut rx) = client.track().await.expect("track");
    let f = typical_flight(3, 0);
    prediction(&ask(&tx, &mut rx, point_request("c", "t", 0, wire(&f[0]))).await);
    tokio::time::advance(Duration::from_secs(3600)).await;
    assert_eq!(
        prediction(&ask(&tx, &mut rx, later("t", 1, &f[1])).await).points_used,
        2
    );
    server.stop().await.expect("clean stop");
}
