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

/// A fast-profile RGB-D session for [`plane_frame`]s of `width` × `height`.
#[cfg(unix)]
fn plane_session(name: &str, width: u32, height: u32) -> scout_proto::v1::CreateSessionRequest {
    use scout_proto::v1;
    let (cx, cy) = (f64::from(width) / 2.0, f64::from(height) / 2.0);
    v1::CreateSessionRequest {
        name: name.into(),
        intrinsics: Some(v1::CameraIntrinsics { fx: 150.0, fy: 150.0, cx, cy, distortion: None }),
        width,
        height,
        input_kind: v1::InputKind::Rgbd as i32,
        depth_scale: 5000.0,
        pipeline: Some(v1::PipelineOptions { profile: v1::PipelineProfile::Fast as i32, ..Default::default() }),
        ..Default::default()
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
        let session =
            client.create_session(plane_session("mapping at shutdown", width, height)).await.unwrap().into_inner();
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

/// `kill -9` while frames are in flight, at several points of one stream: each restart resumes
/// the session from its checkpoint and journal, the client continues after
/// `last_durable_sequence`, and the final trajectory has every frame exactly once.
#[cfg(unix)]
#[test]
fn kill_9_mid_stream_and_resume_keeps_every_frame_exactly_once() {
    use scout_proto::v1;
    use tokio_stream::wrappers::ReceiverStream;
    let root = tempfile::tempdir().unwrap();
    let checkpoints = format!("checkpoints.dir={}", root.path().display());
    let (width, height, total) = (96, 72, 40u64);
    // Kill points from a fixed seed (a small LCG), so a failure can be replayed.
    let mut state = 0x5eed_u64;
    let mut kills: Vec<u64> = (0..3)
        .map(|_| {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            4 + (state >> 33) % (total - 8)
        })
        .collect();
    kills.sort_unstable();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let mut session_id: Option<String> = None;
    for (run, kill_at) in kills.iter().copied().map(Some).chain([None]).enumerate() {
        let (mut child, _lines, addr) = spawn_server(&["--set", &checkpoints]);
        let id = runtime.block_on(async {
            let mut client =
                v1::scout_service_client::ScoutServiceClient::connect(format!("http://{addr}")).await.unwrap();
            let id = match &session_id {
                Some(id) => id.clone(),
                None => client.create_session(plane_session("killed", width, height)).await.unwrap().into_inner().id,
            };
            let (requests, outgoing) = tokio::sync::mpsc::channel(64);
            requests
                .send(v1::TrackRequest {
                    kind: Some(v1::track_request::Kind::Start(v1::TrackStart { session_id: id.clone() })),
                })
                .await
                .unwrap();
            let mut responses = client.track(ReceiverStream::new(outgoing)).await.unwrap().into_inner();
            let Some(v1::track_response::Kind::Ready(ready)) = responses.message().await.unwrap().unwrap().kind else {
                panic!("run {run}: the stream did not start with Ready");
            };
            let next = ready.last_durable_sequence.map_or(0, |s| s + 1);
            let stop = kill_at.map_or(total, |k| k.max(next + 3));
            for sequence in next..stop {
                let frame = plane_frame(sequence, width, height);
                requests.send(v1::TrackRequest { kind: Some(v1::track_request::Kind::Frame(frame)) }).await.unwrap();
            }
            // Wait for all but the last three updates: those frames are still in flight at the kill.
            let wanted = if kill_at.is_some() { stop - next - 3 } else { stop - next };
            for _ in 0..wanted {
                let update = responses.message().await.unwrap().unwrap();
                assert!(matches!(update.kind, Some(v1::track_response::Kind::Update(_))), "run {run}");
            }
            if kill_at.is_none() {
                let trajectory = client
                    .get_trajectory(v1::GetTrajectoryRequest { session_id: id.clone(), keyframes_only: false })
                    .await
                    .unwrap()
                    .into_inner();
                let sequences: Vec<u64> = trajectory.points.iter().map(|p| p.sequence).collect();
                assert_eq!(sequences, (0..total).collect::<Vec<_>>(), "every frame exactly once, in order");
            }
            id
        });
        session_id = Some(id);
        let signal = if kill_at.is_some() { "-KILL" } else { "-TERM" };
        assert!(Command::new("kill").args([signal, &child.id().to_string()]).status().unwrap().success());
        let status = child.wait().unwrap();
        assert_eq!(status.success(), kill_at.is_none(), "run {run} ended with {status}");
    }
}
