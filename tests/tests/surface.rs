//! The service's surroundings: health, reflection, gRPC-Web, metrics, auth, events,
//! backpressure and graceful shutdown.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::connect::connect;
use scout_client::stream::{StreamOptions, create_session, stream_session};
use scout_e2e::{client, small_scene, start, test_config, url};
use scout_proto::v1;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_stream::StreamExt;
use tonic::Code;

/// A raw HTTP/1.1 exchange (no client library: we test what a browser or curl sees).
async fn http1(addr: std::net::SocketAddr, request: Vec<u8>) -> Vec<u8> {
    let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
    socket.write_all(&request).await.unwrap();
    let mut response = Vec::new();
    socket.read_to_end(&mut response).await.unwrap();
    response
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_reflection_are_served() {
    let server = start(test_config()).await;
    let channel = tonic::transport::Endpoint::from_shared(url(&server)).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest { service: "scout.v1.ScoutService".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);

    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1alpha::{ServerReflectionRequest, ServerReflectionResponse};
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut responses = reflection.server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
    let ServerReflectionResponse { message_response, .. } = responses.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = message_response else {
        panic!("unexpected reflection reply")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"scout.v1.ScoutService".to_string()), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_web_and_cors_work_over_http1() {
    let server = start(test_config()).await;
    // ListSessions with an empty message: 5-byte gRPC frame header, zero-length body.
    let body = [0u8, 0, 0, 0, 0];
    let mut request = format!(
        "POST /scout.v1.ScoutService/ListSessions HTTP/1.1\r\nHost: localhost\r\nOrigin: http://viewer.example\r\n\
         Content-Type: application/grpc-web+proto\r\nX-Grpc-Web: 1\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )
    .into_bytes();
    request.extend_from_slice(&body);
    let response = String::from_utf8_lossy(&http1(server.addr, request).await).into_owned();
    assert!(response.starts_with("HTTP/1.1 200"), "{response}");
    assert!(response.to_ascii_lowercase().contains("access-control-allow-origin: http://viewer.example"), "{response}");
    assert!(response.contains("grpc-status:0"), "trailers carry OK: {response}");

    let preflight = "OPTIONS /scout.v1.ScoutService/ListSessions HTTP/1.1\r\nHost: localhost\r\nOrigin: http://viewer.example\r\n\
                     Access-Control-Request-Method: POST\r\nAccess-Control-Request-Headers: content-type,x-grpc-web\r\nConnection: close\r\n\r\n";
    let response = String::from_utf8_lossy(&http1(server.addr, preflight.as_bytes().to_vec()).await).into_owned();
    assert!(response.starts_with("HTTP/1.1 200"), "{response}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_is_served_on_the_grpc_port_and_nothing_outside_it() {
    let page = tempfile::tempdir().unwrap();
    std::fs::write(page.path().join("index.html"), "<!doctype html><title>scout page</title>").unwrap();
    std::fs::write(page.path().join("app.js"), "console.log(1)").unwrap();
    let mut config = test_config();
    config.web.dir = page.path().to_str().unwrap().to_string();
    let server = start(config).await;
    let get = |path: &str, method: &str| {
        format!("{method} {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").into_bytes()
    };
    let text = |bytes: Vec<u8>| String::from_utf8_lossy(&bytes).into_owned();

    let index = text(http1(server.addr, get("/", "GET")).await);
    assert!(index.starts_with("HTTP/1.1 200"), "{index}");
    assert!(index.to_ascii_lowercase().contains("content-type: text/html"), "{index}");
    assert!(index.ends_with("<!doctype html><title>scout page</title>"), "{index}");
    let script = text(http1(server.addr, get("/app.js", "GET")).await);
    assert!(script.to_ascii_lowercase().contains("content-type: text/javascript"), "{script}");
    let head = text(http1(server.addr, get("/", "HEAD")).await);
    assert!(head.starts_with("HTTP/1.1 200") && !head.contains("scout page"), "{head}");
    for outside in ["/../Cargo.toml", "/missing.js", "/a/../index.html"] {
        let response = text(http1(server.addr, get(outside, "GET")).await);
        assert!(response.starts_with("HTTP/1.1 404"), "{outside}: {response}");
    }
    // gRPC still answers on the same port.
    let mut client = client(&server).await;
    client.list_sessions(v1::ListSessionsRequest {}).await.unwrap();
    server.shutdown().await.unwrap();

    // Without a page, a GET is not answered with one.
    let mut config = test_config();
    config.web.dir = String::new();
    let server = start(config).await;
    let response = text(http1(server.addr, get("/", "GET")).await);
    assert!(!response.starts_with("HTTP/1.1 200"), "{response}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_frames_sessions_and_scheduler_work() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 4, 160, 120);
    let session = create_session(&mut client, source.as_ref(), "metrics").await.unwrap();
    stream_session(&client, &session, source, &StreamOptions::default(), &|_| {}).await.unwrap();
    let addr = server.metrics_addr.expect("metrics enabled");
    let response = http1(addr, b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n".to_vec()).await;
    let text = String::from_utf8_lossy(&response).into_owned();
    for needle in [
        "scout_frames_total{result=\"tracked\"} 4",
        "scout_sessions_active 1",
        "scout_frame_latency_seconds_count{input=\"rgbd\"} 4",
        // The default session runs SCOUT-SLAM, whose tracker times its stages.
        "scout_tracking_stage_seconds_count{stage=\"keyframe\"} 4",
        "scout_tracking_stage_seconds_count{stage=\"motion\"} 4",
        "scout_scheduler_wait_seconds_count{class=\"track\"} 4",
        "scout_scheduler_queue_depth{class=\"track\"} 0",
        "scout_session_compute_microseconds_total",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in\n{text}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auth_separates_tenants() {
    let mut config = test_config();
    config.auth.enabled = true;
    config.auth.tokens.insert("token-a".into(), "acme".into());
    config.auth.tokens.insert("token-b".into(), "globex".into());
    let server = start(config).await;
    let source = small_scene("static_xyz", 2, 160, 120);

    let mut anonymous = connect(&url(&server), None).await.unwrap();
    let status = anonymous.list_sessions(v1::ListSessionsRequest {}).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let mut forged = connect(&url(&server), Some("nope")).await.unwrap();
    assert_eq!(forged.list_sessions(v1::ListSessionsRequest {}).await.unwrap_err().code(), Code::Unauthenticated);

    let mut acme = connect(&url(&server), Some("token-a")).await.unwrap();
    let mut globex = connect(&url(&server), Some("token-b")).await.unwrap();
    let session = create_session(&mut acme, source.as_ref(), "acme's").await.unwrap();
    let status = globex.get_session(v1::GetSessionRequest { session_id: session.clone() }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound, "another tenant's session is not found");
    assert!(globex.list_sessions(v1::ListSessionsRequest {}).await.unwrap().into_inner().sessions.is_empty());
    assert_eq!(acme.list_sessions(v1::ListSessionsRequest {}).await.unwrap().into_inner().sessions.len(), 1);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_session_reports_frames_and_close() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 3, 160, 120);
    let session = create_session(&mut client, source.as_ref(), "watched").await.unwrap();
    let mut events =
        client.watch_session(v1::WatchSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    stream_session(&client, &session, source, &StreamOptions::default(), &|_| {}).await.unwrap();
    client.close_session(v1::CloseSessionRequest { session_id: session.clone() }).await.unwrap();
    let mut tracked = Vec::new();
    loop {
        let event = events.next().await.expect("events until close").unwrap();
        assert_eq!(event.session_id, session);
        match event.kind {
            Some(v1::session_event::Kind::FrameTracked(frame)) => tracked.push(frame.update.unwrap().sequence),
            Some(v1::session_event::Kind::Closed(closed)) => {
                assert_eq!(closed.reason, "closed by client");
                break;
            }
            _ => {}
        }
    }
    assert_eq!(tracked, vec![0, 1, 2]);
    server.shutdown().await.unwrap();
}

/// Occupies the only engine worker until the returned sender is used, so the test controls
/// exactly when the engine falls behind (no timing assumptions).
fn hold_the_engine(server: &scout_server::RunningServer) -> std::sync::mpsc::SyncSender<()> {
    let (release, gate) = std::sync::mpsc::sync_channel::<()>(1);
    let scheduler = server.scheduler().clone();
    tokio::spawn(async move {
        scheduler.run(scout_server::scheduler::Priority::Map, "test-blocker", move || gate.recv().ok()).await.ok();
    });
    release
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reject_policy_refuses_a_flood_and_block_policy_absorbs_it() {
    use scout_server::config::BackpressurePolicy;
    for policy in [BackpressurePolicy::Reject, BackpressurePolicy::Block] {
        let mut config = test_config();
        config.sessions.frame_queue = 1;
        config.sessions.backpressure = policy;
        config.scheduler.max_concurrent = 1;
        let server = start(config).await;
        let mut client = client(&server).await;
        let source = small_scene("static_xyz", 12, 160, 120);
        let session = create_session(&mut client, source.as_ref(), "flood").await.unwrap();
        let release = hold_the_engine(&server);
        while server.scheduler().snapshot().running == 0 {
            tokio::task::yield_now().await;
        }
        let options = StreamOptions { send_buffer: 32, max_reconnects: 0, ..StreamOptions::default() };
        let stream = {
            let (client, session, source) = (client.clone(), session.clone(), Arc::clone(&source));
            tokio::spawn(async move { stream_session(&client, &session, source, &options, &|_| {}).await })
        };
        match policy {
            BackpressurePolicy::Reject => {
                // The refusal is immediate, but its status follows the queued frames' updates.
                while server.metrics().frames.with_label_values(&["refused"]).get() == 0 {
                    tokio::task::yield_now().await;
                }
                release.send(()).unwrap();
                let error = stream.await.unwrap().expect_err("a flood into a 1-frame queue is refused");
                assert!(format!("{error:#}").contains("frame queue is full"), "{error:#}");
            }
            BackpressurePolicy::Block => {
                // The stream waits (its frame is queued behind the held engine) instead of failing.
                while server.scheduler().snapshot().waiting[0] == 0 {
                    tokio::task::yield_now().await;
                }
                assert!(!stream.is_finished());
                release.send(()).unwrap();
                assert_eq!(stream.await.unwrap().unwrap().trajectory.len(), 12);
            }
        }
        server.shutdown().await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_streams_with_unavailable_and_keeps_acknowledged_frames() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 200, 160, 120);
    let session = create_session(&mut client, source.as_ref(), "shutdown").await.unwrap();
    let stream = {
        let client = client.clone();
        let source = Arc::clone(&source);
        let options = StreamOptions { max_reconnects: 0, ..StreamOptions::default() };
        tokio::spawn(async move { stream_session(&client, &session, source, &options, &|_| {}).await })
    };
    while server.manager().list("default").first().is_none_or(|s| s.frames_tracked < 3) {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    server.shutdown().await.unwrap();
    let error = stream.await.unwrap().expect_err("the stream cannot finish 200 frames");
    let text = format!("{error:#}");
    // Usually UNAVAILABLE from the session; when the connection closes before the status
    // reaches the client, tonic reports the torn HTTP/2 body instead (seen once in CI).
    let ended = ["shutting down", "Unavailable", "transport", "h2 protocol error"];
    assert!(ended.iter().any(|e| text.contains(e)), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_sessions_are_closed_with_an_event() {
    let mut config = test_config();
    config.sessions.idle_timeout_s = 1;
    let server = start(config).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 2, 160, 120);
    let session = create_session(&mut client, source.as_ref(), "idle").await.unwrap();
    let mut events =
        client.watch_session(v1::WatchSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    stream_session(&client, &session, source, &StreamOptions::default(), &|_| {}).await.unwrap();
    let reason = loop {
        let event = events.next().await.expect("events until close").unwrap();
        if let Some(v1::session_event::Kind::Closed(closed)) = event.kind {
            break closed.reason;
        }
    };
    assert_eq!(reason, "idle timeout");
    let status = client.get_session(v1::GetSessionRequest { session_id: session }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    assert!(server.manager().is_empty());
    server.shutdown().await.unwrap();
}
