//! The real binary: starts, serves, and shuts down cleanly on SIGTERM.

#![allow(clippy::unwrap_used)] // a panic is the failure report

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

#[cfg(unix)]
#[test]
fn sigterm_drains_and_exits_zero() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_scout-server"))
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", ""])
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let listening = lines.by_ref().map(Result::unwrap).find(|line| line.contains("listening")).unwrap();
    let addr = listening.split("addr=").nth(1).unwrap().split_whitespace().next().unwrap().to_string();

    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    runtime.block_on(async {
        let mut client =
            scout_proto::v1::scout_service_client::ScoutServiceClient::connect(format!("http://{addr}")).await.unwrap();
        let sessions = client.list_sessions(scout_proto::v1::ListSessionsRequest {}).await.unwrap().into_inner();
        assert!(sessions.sessions.is_empty());
    });
    drop(runtime);

    let killed = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(killed.success());
    let status = child.wait().unwrap();
    assert!(status.success(), "scout-server exited with {status}");
    let rest: Vec<String> = lines.map(Result::unwrap).collect();
    assert!(rest.iter().any(|l| l.contains("SIGTERM received")), "{rest:?}");
    assert!(rest.iter().any(|l| l.contains("scout-server stopped")), "{rest:?}");
}

#[test]
fn a_bad_config_exits_64_and_names_the_key() {
    let output = Command::new(env!("CARGO_BIN_EXE_scout-server"))
        .args(["--set", "sessions.frame_queue=0", "--print-config"])
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&output.stderr).contains("sessions.frame_queue"));
}
