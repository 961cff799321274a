//! Faults: a panic in one session's engine job (injected through the test-only
//! `scout_server::fault` hook) leaves that session FAILED, with the reason in GetSession and in
//! WatchSession, while a session beside it tracks to the end; a client whose network goes
//! silent without closing the connection has its stream freed by the HTTP/2 keepalive.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::stream::{SessionOptions, StreamOptions, create_session_with, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use scout_server::config::Profile;
use tokio::io::copy_bidirectional;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_in_one_sessions_engine_fails_that_session_only() {
    let server = start(test_config()).await;
    let mut c = client(&server).await;
    let source = small_scene("static_xyz", 10, 80, 60);
    let fast = SessionOptions::profile(Profile::Fast);
    let victim = create_session_with(&mut c, source.as_ref(), "fault-victim", &fast).await.unwrap();
    let bystander = create_session_with(&mut c, source.as_ref(), "fault-bystander", &fast).await.unwrap();
    let mut events =
        c.watch_session(v1::WatchSessionRequest { session_id: victim.clone() }).await.unwrap().into_inner();
    scout_server::fault::panic_on_frame("fault-victim", 4);

    let error = stream_session(&c, &victim, Arc::clone(&source), &StreamOptions::default(), &|_| {})
        .await
        .expect_err("the frame whose engine job panics fails the stream");
    let status = status_of(&error);
    assert_eq!(status.code(), Code::Internal, "{status:?}");

    // WatchSession says so, with the reason.
    let failed = loop {
        let event = events.next().await.expect("events until the failure").unwrap();
        if let Some(v1::session_event::Kind::Failed(failed)) = event.kind {
            break failed;
        }
    };
    assert!(failed.reason.contains("injected fault"), "{}", failed.reason);
    assert_eq!(failed.session.as_ref().unwrap().state(), v1::SessionState::Failed);

    // So does GetSession; the frames before the fault keep their poses.
    let session = c.get_session(v1::GetSessionRequest { session_id: victim.clone() }).await.unwrap().into_inner();
    assert_eq!(session.state(), v1::SessionState::Failed);
    assert!(session.failure.contains("injected fault"), "{}", session.failure);
    assert_eq!(session.frames_tracked, 4);
    let trajectory = c
        .get_trajectory(v1::GetTrajectoryRequest { session_id: victim.clone(), keyframes_only: false })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(trajectory.points.len(), 4);

    // Later frames are refused with the reason, not tracked.
    let refused = stream_session(&c, &victim, Arc::clone(&source), &StreamOptions::default(), &|_| {})
        .await
        .expect_err("a failed session takes no frames");
    let status = status_of(&refused);
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    assert!(status.message().contains("injected fault"), "{}", status.message());

    // The session beside it tracks every frame.
    let report = stream_session(&c, &bystander, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(report.updates, 10);
    assert_eq!(report.trajectory.len(), 10);
    let other = c.get_session(v1::GetSessionRequest { session_id: bystander.clone() }).await.unwrap().into_inner();
    assert_eq!(other.state(), v1::SessionState::Active);
    assert!(other.failure.is_empty());

    assert_eq!(server.metrics().sessions_failed.get(), 1);
    // A failed session is closed like any other.
    c.close_session(v1::CloseSessionRequest { session_id: victim }).await.unwrap();
    c.close_session(v1::CloseSessionRequest { session_id: bystander }).await.unwrap();
    server.shutdown().await.unwrap();
}

/// The gRPC status behind a client error.
fn status_of(error: &anyhow::Error) -> &tonic::Status {
    error
        .chain()
        .find_map(|e| e.downcast_ref::<tonic::Status>())
        .unwrap_or_else(|| panic!("no gRPC status in {error:#}"))
}

/// A TCP relay to `target` for one connection that, once `cut` turns true, stops relaying in
/// both directions but keeps both sockets open: the network went silent, nobody sent a FIN.
async fn silent_relay(target: std::net::SocketAddr) -> (std::net::SocketAddr, watch::Sender<bool>) {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (cut, mut cut_seen) = watch::channel(false);
    tokio::spawn(async move {
        let (mut inbound, _) = listener.accept().await.unwrap();
        let mut outbound = TcpStream::connect(target).await.unwrap();
        tokio::select! {
            _ = copy_bidirectional(&mut inbound, &mut outbound) => {}
            _ = cut_seen.wait_for(|cut| *cut) => {}
        }
        // Held open, silent, until the test ends.
        std::future::pending::<()>().await;
        drop((inbound, outbound));
    });
    (addr, cut)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_whose_network_goes_silent_has_its_stream_freed() {
    let mut config = test_config();
    config.sessions.keepalive_interval_s = 1;
    config.sessions.keepalive_timeout_s = 1;
    let server = start(config).await;
    let mut direct = client(&server).await;
    let source = small_scene("static_xyz", 4, 80, 60);
    let id = create_session_with(&mut direct, source.as_ref(), "vanishing", &SessionOptions::profile(Profile::Fast))
        .await
        .unwrap();

    let (relay, cut) = silent_relay(server.addr).await;
    let mut remote = scout_client::connect::connect(&format!("http://{relay}"), None).await.unwrap();
    let (requests, outgoing) = mpsc::channel(4);
    requests
        .send(v1::TrackRequest {
            kind: Some(v1::track_request::Kind::Start(v1::TrackStart { session_id: id.clone() })),
        })
        .await
        .unwrap();
    let mut responses = remote.track(ReceiverStream::new(outgoing)).await.unwrap().into_inner();
    let ready = responses.message().await.unwrap().unwrap();
    assert!(matches!(ready.kind, Some(v1::track_response::Kind::Ready(_))));
    let session = direct.get_session(v1::GetSessionRequest { session_id: id.clone() }).await.unwrap().into_inner();
    assert!(session.streaming);

    // The client's network goes silent; its stream stays open on its side (`requests` lives).
    cut.send(true).unwrap();
    let mut polls = 0;
    loop {
        let session = direct.get_session(v1::GetSessionRequest { session_id: id.clone() }).await.unwrap().into_inner();
        if !session.streaming {
            break;
        }
        // Keepalive notices within about 2 s; a minute means it never did.
        assert!(polls < 600, "the silent client's stream was not freed");
        polls += 1;
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    // The session itself stays, for the client to reconnect to.
    direct.close_session(v1::CloseSessionRequest { session_id: id }).await.unwrap();
    drop(requests);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unwritable_checkpoint_directory_is_reported_while_tracking_goes_on() {
    let root = tempfile::tempdir().unwrap();
    let mut config = test_config();
    config.checkpoints.dir = root.path().display().to_string();
    let server = start(config).await;
    let mut c = client(&server).await;
    let source = small_scene("static_xyz", 24, 80, 60);
    // A keyframe (so a checkpoint) every few frames.
    let mut options = SessionOptions::profile(Profile::Fast);
    options.pipeline.odometry.keyframe_flow_px = Some(1.0);
    let id = create_session_with(&mut c, source.as_ref(), "disk trouble", &options).await.unwrap();
    let part = |frames| StreamOptions { stop_after: Some(frames), ..StreamOptions::default() };
    let get = |c: &mut scout_client::connect::ScoutClient, id: &str| {
        let request = v1::GetSessionRequest { session_id: id.to_string() };
        let mut c = c.clone();
        async move { c.get_session(request).await.unwrap().into_inner() }
    };
    stream_session(&c, &id, Arc::clone(&source), &part(4), &|_| {}).await.unwrap();
    assert!(get(&mut c, &id).await.checkpoint_error.is_empty());

    // The session's directory turns into a file: nothing can be written inside it any more.
    let dir = root.path().join(&id);
    let moved = root.path().join("moved-away");
    std::fs::rename(&dir, &moved).unwrap();
    std::fs::write(&dir, b"not a directory").unwrap();
    let failures = server.metrics().checkpoint_failures.get();
    stream_session(&c, &id, Arc::clone(&source), &part(10), &|_| {}).await.unwrap();
    let session = get(&mut c, &id).await;
    assert_eq!(session.frames_tracked, 14, "tracking goes on");
    assert!(session.checkpoint_error.contains("checkpoint failed"), "{:?}", session.checkpoint_error);
    assert!(server.metrics().checkpoint_failures.get() > failures);

    // Writable again: the next checkpoint succeeds and the report clears.
    std::fs::remove_file(&dir).unwrap();
    std::fs::rename(&moved, &dir).unwrap();
    stream_session(&c, &id, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    let session = get(&mut c, &id).await;
    assert_eq!(session.frames_tracked, 24);
    assert!(session.checkpoint_error.is_empty(), "{:?}", session.checkpoint_error);
    c.close_session(v1::CloseSessionRequest { session_id: id }).await.unwrap();
    server.shutdown().await.unwrap();
}
