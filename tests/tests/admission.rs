//! Admission against the device memory budget: a server whose budget holds one mapping session
//! admits it, refuses the next with RESOURCE_EXHAUSTED naming the config key, and admits again
//! once the first closes. The admitted session's mapping runs through the scheduler's map class.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::stream::{SessionOptions, StreamOptions, create_session_with, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use scout_server::config::{MappingMode, Profile};
use scout_slam::map::MapperConfig;
use scout_slam::map::worker::DEFAULT_UNIT_ITERATIONS;
use tonic::Code;

/// The odometry: these tests are about the map and the budget, not the tracker.
fn fast() -> SessionOptions {
    SessionOptions::profile(Profile::Fast)
}

const MIB: u64 = 1024 * 1024;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_memory_budget_admits_one_mapping_session_and_refuses_the_next() {
    let mut config = test_config();
    config.mapping.enabled = MappingMode::On;
    // Learn what one such session reserves from a server with room for many.
    config.scheduler.device_memory_budget_mb = 1 << 20;
    let source = small_scene("static_xyz", 12, 80, 60);
    let server = start(config.clone()).await;
    let mut probe = client(&server).await;
    let id = create_session_with(&mut probe, source.as_ref(), "probe", &fast()).await.unwrap();
    let session = probe.get_session(v1::GetSessionRequest { session_id: id }).await.unwrap().into_inner();
    let reserved = session.reserved_memory_bytes;
    assert!(reserved > 10 * MIB, "a mapping session reserves its Gaussian cap: {reserved} bytes");
    server.shutdown().await.unwrap();

    // Room for one and a half sessions.
    config.scheduler.device_memory_budget_mb = (reserved * 3 / 2).div_ceil(MIB);
    let server = start(config).await;
    let mut c = client(&server).await;
    let first = create_session_with(&mut c, source.as_ref(), "first", &fast()).await.unwrap();
    let refused = create_session_with(&mut c, source.as_ref(), "second", &fast()).await.unwrap_err();
    let status = refused.downcast_ref::<tonic::Status>().expect("a gRPC status");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("scheduler.device_memory_budget_mb"), "{}", status.message());
    assert!(status.message().contains(&format!("{:.1} MiB", reserved as f64 / MIB as f64)), "{}", status.message());
    assert_eq!(server.manager().budget().reserved_bytes(), reserved);
    let metrics = server.metrics();
    assert_eq!(metrics.device_memory_reserved_bytes.get(), reserved as i64);
    assert_eq!(metrics.device_memory_budget_bytes.get(), (reserved * 3 / 2).div_ceil(MIB) as i64 * MIB as i64);

    let report = stream_session(&c, &first, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert!(report.keyframes >= 1);
    c.close_session(v1::CloseSessionRequest { session_id: first }).await.unwrap();
    // Every mapping unit was a map-class scheduler job: the final refinement alone is
    // ⌈iterations / unit⌉ of them, the final bundle adjustment one more, and the keyframes more.
    let refine_units = MapperConfig::cpu().final_refine_iterations.div_ceil(DEFAULT_UNIT_ITERATIONS) as u64;
    let map_jobs = server.scheduler().snapshot().completed[2];
    assert!(map_jobs > refine_units + 1, "{map_jobs} map-class jobs, expected more than {}", refine_units + 1);
    assert!(metrics.scheduler_run.with_label_values(&["map"]).get_sample_count() >= map_jobs);

    // The close released the reservation: the next session fits.
    assert_eq!(server.manager().budget().reserved_bytes(), 0);
    let third = create_session_with(&mut c, source.as_ref(), "third", &fast()).await.unwrap();
    c.close_session(v1::CloseSessionRequest { session_id: third }).await.unwrap();
    server.shutdown().await.unwrap();
}
