//! Mapping uncertainty through the API: a session that maps with uncertainty on gets `u_map` on
//! its keyframe updates (the mapper's current MUNet on the keyframe's features) once the mapper
//! has warmed MUNet up, at the patch size of `u_track` and in the session's encoding.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::source::{FrameSource, SynthSource};
use scout_client::stream::{SessionOptions, create_session_with};
use scout_e2e::{client, start, test_config};
use scout_proto::v1;
use scout_server::config::MappingMode;
use scout_synth::SynthConfig;
use tokio_stream::wrappers::ReceiverStream;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mapped_keyframe_updates_carry_u_map() {
    let mut config = test_config();
    config.mapping.enabled = MappingMode::On;
    // The tracker waits for its mapper with one keyframe queued: the mapper is never more than a
    // few keyframes behind, so later keyframes find MUNet trained whatever the machine's speed.
    config.mapping.wait_for_mapper = true;
    config.mapping.inbox = 1;
    let server = start(config).await;
    let mut client = client(&server).await;
    // The room filmed at 10 Hz, so the camera moves three times as far per frame: at 30 Hz this
    // slow camera's forced keyframes are redundant and removed, and it makes too few keyframes.
    let mut scene = SynthConfig::preset("static_xyz").unwrap();
    (scene.frames, scene.width, scene.height, scene.fps) = (40, 80, 60, 10.0);
    let source: Arc<dyn FrameSource> = Arc::new(SynthSource::new("static_xyz", scene).unwrap());
    let session = create_session_with(&mut client, source.as_ref(), "u_map", &SessionOptions::default()).await.unwrap();

    let (tx, rx) = tokio::sync::mpsc::channel::<v1::TrackRequest>(64);
    let start = v1::TrackStart { session_id: session.clone() };
    tx.send(v1::TrackRequest { kind: Some(v1::track_request::Kind::Start(start)) }).await.unwrap();
    let mut inbound = client.track(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let mut updates = Vec::new();
    for index in 0..source.len() {
        let frame = source.frame(index).unwrap().to_proto(index as u64);
        tx.send(v1::TrackRequest { kind: Some(v1::track_request::Kind::Frame(frame)) }).await.unwrap();
        // One frame at a time: each update arrives before the next frame is sent.
        loop {
            match inbound.message().await.unwrap() {
                Some(v1::TrackResponse { kind: Some(v1::track_response::Kind::Update(update)) }) => {
                    updates.push(update);
                    break;
                }
                Some(_) => {}
                None => panic!("the stream ended early"),
            }
        }
        // Enough once a keyframe carried u_map (the mapper is slow on a CPU: keep CI short).
        if updates.last().is_some_and(|u| u.u_map.is_some()) {
            break;
        }
    }
    drop(tx);

    let keyframes: Vec<&v1::TrackUpdate> = updates.iter().filter(|u| u.is_keyframe).collect();
    assert!(updates.iter().all(|u| u.is_keyframe || u.u_map.is_none()), "only keyframes carry u_map");
    assert!(keyframes[0].u_map.is_none(), "the first keyframe comes before MUNet's warm-up");
    let with_u_map: Vec<&v1::PixelMap> = keyframes.iter().filter_map(|u| u.u_map.as_ref()).collect();
    assert!(!with_u_map.is_empty(), "no keyframe of {} carried u_map", keyframes.len());
    for (update, u_map) in keyframes.iter().filter_map(|u| u.u_map.as_ref().map(|m| (u, m))) {
        assert_eq!(u_map.encoding, v1::MapEncoding::Png8 as i32);
        assert!(u_map.width > 0 && u_map.height > 0 && u_map.data.starts_with(b"\x89PNG"));
        if let Some(u_track) = &update.u_track {
            assert_eq!((u_map.width, u_map.height), (u_track.width, u_track.height), "patch resolution");
        }
    }

    client.close_session(v1::CloseSessionRequest { session_id: session }).await.unwrap();
    server.shutdown().await.unwrap();
}
