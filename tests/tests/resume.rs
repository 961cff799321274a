//! Reconnecting to a session continues after the last durable frame and loses nothing.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::stream::{StreamOptions, create_session, fetch_trajectory, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use tokio_stream::wrappers::ReceiverStream;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_cut_short_resumes_without_losing_or_repeating_frames() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 12, 160, 120);
    let session = create_session(&mut client, source.as_ref(), "resume").await.unwrap();

    let first = StreamOptions { stop_after: Some(5), ..StreamOptions::default() };
    let report = stream_session(&client, &session, Arc::clone(&source), &first, &|_| {}).await.unwrap();
    assert_eq!(report.trajectory.len(), 5);

    let report =
        stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(report.updates, 7, "the second stream sends only the frames after the durable one");
    let trajectory = fetch_trajectory(&client, &session).await.unwrap();
    assert_eq!(trajectory.len(), 12);
    let gt = source.ground_truth().unwrap();
    for (estimate, truth) in trajectory.iter().zip(&gt) {
        assert_eq!(estimate.timestamp_s, truth.timestamp_s, "every frame exactly once, in order");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abruptly_dropped_stream_keeps_every_acknowledged_frame() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 10, 160, 120);
    let session = create_session(&mut client, source.as_ref(), "drop").await.unwrap();

    // Send 6 frames, read 3 updates, then vanish without half-closing.
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tx.send(v1::TrackRequest {
        kind: Some(v1::track_request::Kind::Start(v1::TrackStart { session_id: session.clone() })),
    })
    .await
    .unwrap();
    for index in 0..6 {
        let frame = source.frame(index).unwrap().to_proto(index as u64);
        tx.send(v1::TrackRequest { kind: Some(v1::track_request::Kind::Frame(frame)) }).await.unwrap();
    }
    let mut inbound = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let mut acknowledged = 0;
    while acknowledged < 3 {
        if let Some(v1::TrackResponse { kind: Some(v1::track_response::Kind::Update(_)) }) =
            inbound.message().await.unwrap()
        {
            acknowledged += 1;
        }
    }
    drop(inbound);
    drop(tx);

    // The resumed stream starts after whatever the server made durable (at least the 3 acked).
    let report =
        stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert!(report.updates <= 7, "resumed after at least the acknowledged frames, sent {}", report.updates);
    let trajectory = fetch_trajectory(&client, &session).await.unwrap();
    assert_eq!(trajectory.len(), 10);
    let stamps: Vec<f64> = trajectory.iter().map(|e| e.timestamp_s).collect();
    let expected: Vec<f64> = source.ground_truth().unwrap().iter().map(|e| e.timestamp_s).collect();
    assert_eq!(stamps, expected);
    server.shutdown().await.unwrap();
}
