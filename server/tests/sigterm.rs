//! The real binary: starts, serves, and shuts down cleanly on SIGTERM.

#![allow(clippy::unwrap_used)] // a panic is the failure report

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};

/// The server binary on an ephemeral port with `extra` arguments: the process, the rest of its
/// log, and the address it listens on.
#[cfg(unix)]
fn spawn_server(extra: &[&str]) -> (Child, std::io::Lines<BufReader<ChildStdout>>, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_scout-server"))
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", ""])
        .args(extra)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let listening = lines.by_ref().map(Result::unwrap).find(|line| line.contains("listening")).unwrap();
    let addr = listening.split("addr=").nth(1).unwrap().split_whitespace().next().unwrap().to_string();
    (child, lines, addr)
}

#[cfg(unix)]
#[test]
fn sigterm_drains_and_exits_zero() {
    let (mut child, lines, addr) = spawn_server(&[]);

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

/// A raw RGB-D frame of a textured plane 2 m away, `sequence` pixels to the right.
#[cfg(unix)]
fn plane_frame(sequence: u64, width: u32, height: u32) -> scout_proto::v1::Frame {
    let mut color = Vec::with_capacity((width * height * 3) as usize);
    let mut depth = Vec::with_capacity((width * height * 2) as usize);
    for y in 0..height {
        for x in 0..width {
            let u = f64::from(x) + sequence as f64;
            let v = f64::from(y);
            let shade = 128.0 + 60.0 * (u * 0.21).sin() * (v * 0.17).cos() + 40.0 * ((u + v) * 0.05).sin();
            color.extend([shade as u8; 3]);
            depth.extend(10_000u16.to_le_bytes());
        }
    }
    scout_proto::v1::Frame {
        sequence,
        timestamp_s: sequence as f64 / 30.0,
        color,
        color_encoding: scout_proto::v1::ColorEncoding::RawRgb8 as i32,
        depth,
        depth_encoding: scout_proto::v1::DepthEncoding::RawU16 as i32,
    }
}

/// SIGTERM while a session maps (the `paper` preset on the CPU, whose final refinement takes
/// minutes here) still exits within the grace period, with what it had.
#[cfg(unix)]
#[test]
fn sigterm_with_a_mapping_session_exits_within_the_grace_period() {
    use scout_proto::v1;
    let grace_s = 2;
    let grace = format!("shutdown.grace_s={grace_s}");
    let (mut child, lines, addr) =
        spawn_server(&["--set", "mapping.enabled=true", "--set", "mapping.preset=paper", "--set", &grace]);

    let (width, height) = (160, 120);
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    runtime.block_on(async {
        let mut client = v1::scout_service_client::ScoutServiceClient::connect(format!("http://{addr}")).await.unwrap();
        let session = client
            .create_session(v1::CreateSessionRequest {
                name: "mapping at shutdown".into(),
                intrinsics: Some(v1::CameraIntrinsics { fx: 150.0, fy: 150.0, cx: 80.0, cy: 60.0, distortion: None }),
                width,
                height,
                input_kind: v1::InputKind::Rgbd as i32,
                depth_scale: 5000.0,
                pipeline: Some(v1::PipelineOptions { profile: v1::PipelineProfile::Fast as i32, ..Default::default() }),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let mut requests = vec![v1::TrackRequest {
            kind: Some(v1::track_request::Kind::Start(v1::TrackStart { session_id: session.id.clone() })),
        }];
        requests.extend(
            (0..3).map(|s| v1::TrackRequest {
                kind: Some(v1::track_request::Kind::Frame(plane_frame(s, width, height))),
            }),
        );
        let mut responses = client.track(tokio_stream::iter(requests)).await.unwrap().into_inner();
        let mut updates = 0;
        while let Some(response) = responses.message().await.unwrap() {
            if matches!(response.kind, Some(v1::track_response::Kind::Update(_))) {
                updates += 1;
            }
        }
        assert_eq!(updates, 3);
    });
    drop(runtime);

    let killed = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(killed.success());
    // Generous against the grace period, far below the minutes the refinement would take.
    let mut waited = 0;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if waited > 600 {
            child.kill().unwrap();
            panic!("scout-server still running 60 s after SIGTERM with shutdown.grace_s = {grace_s}");
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
        waited += 1;
    };
    assert!(status.success(), "scout-server exited with {status}");
    let rest: Vec<String> = lines.map(Result::unwrap).collect();
    assert!(rest.iter().any(|l| l.contains("scout-server stopped")), "{rest:?}");
}
