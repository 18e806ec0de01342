//! SIGHUP reloads the registry (its own test binary: the signal reaches every server in the process).
use std::time::Duration;

use balltraj_tests::*;

#[tokio::test]
async fn sighup_reloads_the_registry() {
    let registry = registry_with_one_model();
    let server = TestServer::start_with(registry.path(), |_| {}).await;
    let mut client = server.client().await;
    // An answer means serve() has registered its SIGHUP handler.
    assert_eq!(client.list_models().await.expect("list").len(), 1);

    write_model(registry.path(), &test_model(BALL, "2", [0.0, 0.0, 0.0]));
    let status = std::process::Command::new("kill")
        .args(["-HUP", &std::process::id().to_string()])
        .status()
        .expect("run kill");
    assert!(status.success());
    // The reload runs in the background; poll the server (not the clock) until it shows version 2.
    let reloaded = async {
        loop {
            let models = client.list_models().await.expect("list");
            if models.iter().any(|m| m.version == "2" && m.is_default) {
                return models.len();
            }
            tokio::task::yield_now().await;
        }
    };
    let n = tokio::time::timeout(Duration::from_secs(60), reloaded)
        .await
        .expect("reloaded on SIGHUP");
    assert_eq!(n, 2);
    server.stop().await.expect("clean stop");
}
