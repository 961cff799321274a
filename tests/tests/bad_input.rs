//! Bad input gets the right status, and neither the server, the session it was sent to, nor
//! any other session is harmed.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::connect::ScoutClient;
use scout_client::source::FrameSource;
use scout_client::stream::{StreamOptions, create_session, fetch_trajectory, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

/// Sends `frames` on one Track stream and returns the updates received and the final status
/// (`None` when the stream ended cleanly).
async fn track_raw(
    client: &mut ScoutClient,
    session: &str,
    frames: Vec<v1::Frame>,
) -> (Vec<v1::TrackUpdate>, Option<tonic::Status>) {
    let (tx, rx) = tokio::sync::mpsc::channel(frames.len() + 1);
    tx.send(v1::TrackRequest {
        kind: Some(v1::track_request::Kind::Start(v1::TrackStart { session_id: session.into() })),
    })
    .await
    .unwrap();
    for frame in frames {
        tx.send(v1::TrackRequest { kind: Some(v1::track_request::Kind::Frame(frame)) }).await.unwrap();
    }
    drop(tx);
    let mut updates = Vec::new();
    let mut inbound = match client.track(ReceiverStream::new(rx)).await {
        Ok(response) => response.into_inner(),
        Err(status) => return (updates, Some(status)),
    };
    loop {
        match inbound.message().await {
            Ok(Some(v1::TrackResponse { kind: Some(v1::track_response::Kind::Update(update)) })) => {
                updates.push(update)
            }
            Ok(Some(_)) => {}
            Ok(None) => return (updates, None),
            Err(status) => return (updates, Some(status)),
        }
    }
}

fn frame(source: &dyn FrameSource, index: usize) -> v1::Frame {
    source.frame(index).unwrap().to_proto(index as u64)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_frames_are_rejected_and_the_session_goes_on() {
    let mut config = test_config();
    config.sessions.max_message_bytes = 256 * 1024;
    let server = start(config).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 8, 160, 120);
    let session = create_session(&mut client, source.as_ref(), "victim").await.unwrap();

    // A bystander session streams at the same time and must finish untouched.
    let bystander = {
        let mut client = client.clone();
        let source = small_scene("static_xyz", 8, 160, 120);
        tokio::spawn(async move {
            let session = create_session(&mut client, source.as_ref(), "bystander").await.unwrap();
            stream_session(&client, &session, source, &StreamOptions::default(), &|_| {}).await.unwrap()
        })
    };

    let (updates, status) =
        track_raw(&mut client, &session, vec![frame(source.as_ref(), 0), frame(source.as_ref(), 1)]).await;
    assert_eq!((updates.len(), status.map(|s| s.code())), (2, None));

    let mut undecodable = frame(source.as_ref(), 2);
    undecodable.color = b"definitely not a png".to_vec();
    undecodable.color_encoding = v1::ColorEncoding::Png as i32;
    let mut wrong_size = frame(source.as_ref(), 2);
    wrong_size.color.truncate(100);
    let mut no_depth = frame(source.as_ref(), 2);
    no_depth.depth.clear();
    let mut no_encoding = frame(source.as_ref(), 2);
    no_encoding.color_encoding = 0;
    let out_of_order = frame(source.as_ref(), 1);
    let mut nan_time = frame(source.as_ref(), 2);
    nan_time.timestamp_s = f64::NAN;
    let cases = [
        ("undecodable image", undecodable, Code::InvalidArgument, "decode"),
        ("wrong size", wrong_size, Code::InvalidArgument, "expected"),
        ("missing depth", no_depth, Code::InvalidArgument, "depth"),
        ("missing encoding", no_encoding, Code::InvalidArgument, "color_encoding"),
        ("out-of-order sequence", out_of_order, Code::InvalidArgument, "sequence"),
        ("NaN timestamp", nan_time, Code::InvalidArgument, "timestamp"),
    ];
    for (what, bad, code, needle) in cases {
        let (updates, status) = track_raw(&mut client, &session, vec![bad, frame(source.as_ref(), 3)]).await;
        let status = status.unwrap_or_else(|| panic!("{what}: stream ended without an error"));
        assert_eq!(status.code(), code, "{what}: {status:?}");
        assert!(status.message().contains(needle), "{what}: message {:?} should mention {needle:?}", status.message());
        assert!(updates.is_empty(), "{what}: nothing after a bad frame is tracked");
    }

    // Oversized: one message above sessions.max_message_bytes.
    let mut huge = frame(source.as_ref(), 2);
    huge.color = vec![0; 300 * 1024];
    let (_, status) = track_raw(&mut client, &session, vec![huge]).await;
    let status = status.expect("oversized frame is refused");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("max_message_bytes"), "{}", status.message());

    // The session is intact: it still holds frames 0 and 1 and takes frame 2 onwards.
    let info = client.get_session(v1::GetSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    assert_eq!((info.frames_tracked, info.last_durable_sequence), (2, Some(1)));
    let report =
        stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(report.updates, 6);
    assert_eq!(fetch_trajectory(&client, &session).await.unwrap().len(), 8);

    let bystander = bystander.await.unwrap();
    assert_eq!(bystander.trajectory.len(), 8);
    assert_eq!(bystander.reconnects, 0);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_the_right_status() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 2, 160, 120);
    let camera = source.camera();
    let good = v1::CreateSessionRequest {
        name: "x".into(),
        intrinsics: Some(scout_proto::convert::camera_to_proto(&camera)),
        width: camera.width,
        height: camera.height,
        input_kind: v1::InputKind::Rgbd as i32,
        depth_scale: 5000.0,
        tracker: None,
        uncertainty_encoding: 0,
        pipeline: None,
    };
    let mut nan = good.clone();
    nan.intrinsics.as_mut().unwrap().fx = f64::NAN;
    let mut zero_size = good.clone();
    zero_size.width = 0;
    let mut no_intrinsics = good.clone();
    no_intrinsics.intrinsics = None;
    let mut negative_scale = good.clone();
    negative_scale.depth_scale = -1.0;
    let mut no_kind = good.clone();
    no_kind.input_kind = 0;
    let with_pipeline = |pipeline: v1::PipelineOptions, tracker: Option<v1::TrackerOverrides>| {
        v1::CreateSessionRequest { pipeline: Some(pipeline), tracker, ..good.clone() }
    };
    let huge_window = with_pipeline(
        v1::PipelineOptions {
            tracker: Some(v1::BundleOverrides { window: Some(1_000_000_000), ..Default::default() }),
            ..Default::default()
        },
        None,
    );
    let fast = v1::PipelineProfile::Fast as i32;
    let fast_with_uncertainty =
        with_pipeline(v1::PipelineOptions { profile: fast, uncertainty: Some(true), ..Default::default() }, None);
    let odometry_keys_on_scout = with_pipeline(
        v1::PipelineOptions::default(),
        Some(v1::TrackerOverrides { pyramid_levels: Some(3), ..Default::default() }),
    );
    let kind_against_profile = with_pipeline(
        v1::PipelineOptions { profile: fast, ..Default::default() },
        Some(v1::TrackerOverrides { kind: v1::TrackerKind::BundleAdjustment as i32, ..Default::default() }),
    );
    let mut monocular_fast = with_pipeline(v1::PipelineOptions { profile: fast, ..Default::default() }, None);
    monocular_fast.input_kind = v1::InputKind::Rgb as i32;
    for (what, request, code) in [
        ("a BA window of 10^9 keyframes", huge_window, Code::InvalidArgument),
        ("uncertainty in the fast profile", fast_with_uncertainty, Code::InvalidArgument),
        ("odometry overrides on a scout session", odometry_keys_on_scout, Code::InvalidArgument),
        ("tracker.kind against pipeline.profile", kind_against_profile, Code::InvalidArgument),
        ("a monocular fast session", monocular_fast, Code::InvalidArgument),
        ("NaN intrinsics", nan, Code::InvalidArgument),
        ("zero width", zero_size, Code::InvalidArgument),
        ("missing intrinsics", no_intrinsics, Code::InvalidArgument),
        ("negative depth scale", negative_scale, Code::InvalidArgument),
        ("no input kind", no_kind, Code::InvalidArgument),
    ] {
        let status = client.create_session(request).await.unwrap_err();
        assert_eq!(status.code(), code, "{what}: {status:?}");
    }
    assert!(server.manager().is_empty(), "no refused request leaves a session behind");

    let unknown = "0123456789abcdef0123456789abcdef".to_string();
    let status = client.get_session(v1::GetSessionRequest { session_id: unknown.clone() }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    let (_, status) = track_raw(&mut client, &unknown, vec![frame(source.as_ref(), 0)]).await;
    assert_eq!(status.unwrap().code(), Code::NotFound);
    let status = client.close_session(v1::CloseSessionRequest { session_id: unknown }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);

    // A stream whose first message is a frame, not `start`.
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tx.send(v1::TrackRequest { kind: Some(v1::track_request::Kind::Frame(frame(source.as_ref(), 0))) }).await.unwrap();
    drop(tx);
    let status = match client.track(ReceiverStream::new(rx)).await {
        Err(status) => status,
        Ok(response) => response.into_inner().message().await.unwrap_err(),
    };
    assert_eq!(status.code(), Code::InvalidArgument);

    // A session that does not map (the server maps by default only with a real GPU): Render and
    // ExportMap say how to turn it on.
    let session = client.create_session(good).await.unwrap().into_inner().id;
    let status =
        client.render(v1::RenderRequest { session_id: session.clone(), ..Default::default() }).await.unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition);
    assert!(status.message().contains("mapping.enabled"), "{}", status.message());
    let status = match client.export_map(v1::ExportMapRequest { session_id: session.clone() }).await {
        Err(status) => status,
        Ok(response) => response.into_inner().message().await.unwrap_err(),
    };
    assert_eq!(status.code(), Code::FailedPrecondition);

    let closed =
        client.close_session(v1::CloseSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    assert_eq!(closed.session.unwrap().state, v1::SessionState::Closed as i32);
    let status = client.get_session(v1::GetSessionRequest { session_id: session }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_session_limit_refuses_with_resource_exhausted() {
    let mut config = test_config();
    config.sessions.max_sessions = 2;
    let server = start(config).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 2, 160, 120);
    for _ in 0..2 {
        create_session(&mut client, source.as_ref(), "ok").await.unwrap();
    }
    let error = create_session(&mut client, source.as_ref(), "one too many").await.unwrap_err();
    let status = error.downcast_ref::<tonic::Status>().expect("a gRPC status");
    assert_eq!(status.code(), Code::ResourceExhausted);
    assert!(status.message().contains("max_sessions"));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_may_ask_for_less_than_the_server_allows_never_more() {
    let mut config = test_config();
    config.mapping.enabled = scout_server::config::MappingMode::Off;
    config.uncertainty.enabled = false;
    let server = start(config).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 2, 160, 120);
    let camera = source.camera();
    let request = |pipeline: v1::PipelineOptions| v1::CreateSessionRequest {
        name: "options".into(),
        intrinsics: Some(scout_proto::convert::camera_to_proto(&camera)),
        width: camera.width,
        height: camera.height,
        input_kind: v1::InputKind::Rgbd as i32,
        pipeline: Some(pipeline),
        ..Default::default()
    };
    for (asked, key) in [
        (v1::PipelineOptions { mapping: Some(true), ..Default::default() }, "mapping.enabled"),
        (v1::PipelineOptions { uncertainty: Some(true), ..Default::default() }, "uncertainty.enabled"),
    ] {
        let status = client.create_session(request(asked)).await.unwrap_err();
        assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
        assert!(status.message().contains(key), "{}", status.message());
    }
    // Asking for less is granted, and Session shows every option resolved.
    let less = v1::PipelineOptions {
        mapping: Some(false),
        tracker: Some(v1::BundleOverrides { window: Some(12), ..Default::default() }),
        ..Default::default()
    };
    let session = client.create_session(request(less)).await.unwrap().into_inner();
    let resolved = session.pipeline.unwrap();
    assert_eq!(resolved.profile, v1::PipelineProfile::Scout as i32);
    assert_eq!((resolved.uncertainty, resolved.mapping), (Some(false), Some(false)));
    assert_eq!(resolved.tracker.unwrap().window, Some(12));
    assert!(session.pipeline_description.starts_with("SCOUT-SLAM"), "{}", session.pipeline_description);
    assert!(session.pipeline_description.contains("uncertainty off"), "{}", session.pipeline_description);
    let fast = v1::PipelineOptions { profile: v1::PipelineProfile::Fast as i32, ..Default::default() };
    let session = client.create_session(request(fast)).await.unwrap().into_inner();
    assert!(session.pipeline_description.contains("not SCOUT-SLAM"), "{}", session.pipeline_description);
    server.shutdown().await.unwrap();
}
