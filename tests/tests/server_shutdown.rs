//! Graceful shutdown end to end: open streams get the answers to what the server has read and then
//! a final UNAVAILABLE status; `serve` returns; a client that never reads cannot hold the server past
//! `--shutdown-grace`.
use std::time::Duration;

use balltraj_tests::*;

/// Guards against a hang (a failure mode of these tests), not a speed target.
const HANG_GUARD: Duration = Duration::from_secs(60);

#[tokio::test]
async fn shutdown_answers_what_was_read_then_ends_streams_with_unavailable() {
    let registry = registry_with_one_model();
    let mut server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;
    let (tx, mut rx) = client.track().await.expect("track");
    let f = typical_flight(5, 0);
    for (i, p) in f.iter().enumerate() {
        let mut r = point_request("c", "t", i as u64, wire(p));
        if i > 0 {
            r.ball_type.clear();
        }
        tx.send(r).await.expect("send");
    }
    for i in 0..f.len() {
        let r = rx.next().await.expect("open").expect("no status");
        assert_eq!(
            (r.seq, prediction(&r).points_used),
            (i as u64, i as u32 + 1)
        );
    }

    server.begin_shutdown();
    let ended = tokio::time::timeout(HANG_GUARD, rx.next())
        .await
        .expect("stream ended");
    match ended {
        Some(Err(balltraj_client::ClientError::Status(s))) => {
            assert_eq!(s.code(), tonic::Code::Unavailable, "{s:?}");
            assert_eq!(s.message(), "server shutting down");
        }
        other => panic!("expected UNAVAILABLE, got {other:?}"),
    }
    tokio::time::timeout(HANG_GUARD, server.join())
        .await
        .expect("serve returned")
        .expect("clean stop");
    // Nothing listens any more.
    assert!(client.list_models().await.is_err());
}

#[tokio::test]
async fn a_client_that_never_reads_cannot_hold_the_server_past_the_grace() {
    let registry = registry_with_one_model();
    let mut server = TestServer::start_with(registry.path(), |c| {
        c.stream_buffer = 1;
        c.shutdown_grace = Duration::from_millis(300);
    })
    .await;
    let mut client = server.client().await;
    let (tx, _rx_never_read) = client.track().await.expect("track");
    let flights: Vec<_> = (0..10).map(|k| typical_flight(400, k)).collect();
    // Megabytes of responses, far more than the stream queue and the HTTP/2 windows hold: the
    // server blocks on the full response queue (backpressure), and the sender blocks in turn.
    let sender = tokio::spawn(async move {
        for i in 0..400 {
            for (k, f) in flights.iter().enumerate() {
                let mut r = point_request("c", &format!("t{k}"), (i * 10 + k) as u64, wire(&f[i]));
                if i > 0 {
                    r.ball_type.clear();
                }
                if tx.send(r).await.is_err() {
                    return;
                }
            }
        }
    });
    // Wait (by polling the server's own metric, not the clock) until the server is held up.
    let held_up = async {
        loop {
            let text = server.metrics_text().await;
            let waits = text
                .lines()
                .find_map(|l| l.strip_prefix("balltraj_backpressure_waits_total "))
                .and_then(|v| v.parse::<u64>().ok())
                .unwrap_or(0);
            if waits > 0 {
                break;
            }
            tokio::task::yield_now().await;
        }
    };
    tokio::time::timeout(HANG_GUARD, held_up)
        .await
        .expect("the server never blocked on the slow reader");
    server.begin_shutdown();
    tokio::time::timeout(HANG_GUARD, server.join())
        .await
        .expect("serve returned")
        .expect("clean stop");
    sender.abort();
}
