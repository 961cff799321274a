//! Mapping through the API: a session of a server with `mapping.enabled` builds a 3DGS map from
//! its keyframes; Render draws it from any camera and ExportMap streams it as a 3DGS PLY file,
//! which an independent parser reads back here.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::stream::{SessionOptions, StreamOptions, create_session_with, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use scout_server::config::{MappingMode, Profile};
use scout_slam::image::{ColorEncoding, decode_color};
use tonic::Code;

/// The odometry: these tests are about the map and the budget, not the tracker.
fn fast() -> SessionOptions {
    SessionOptions::profile(Profile::Fast)
}

/// The properties of a 3DGS vertex, in the order viewers expect.
const PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0",
    "rot_1", "rot_2", "rot_3",
];

/// Parses a binary little-endian PLY with one float vertex element; returns the vertex records.
fn parse_ply(bytes: &[u8]) -> Vec<[f32; 17]> {
    let end = bytes.windows(11).position(|w| w == b"end_header\n").expect("a PLY header") + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    let mut lines = header.lines();
    assert_eq!(lines.next(), Some("ply"));
    assert_eq!(lines.next(), Some("format binary_little_endian 1.0"));
    let mut count = None;
    let mut properties = Vec::new();
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["element", "vertex", n] => count = Some(n.parse::<usize>().unwrap()),
            ["property", "float", name] => properties.push((*name).to_string()),
            ["comment", ..] | ["end_header"] => {}
            other => panic!("unexpected header line {other:?}"),
        }
    }
    assert_eq!(properties, PROPERTIES.map(String::from).to_vec());
    let count = count.expect("a vertex count");
    let body = &bytes[end..];
    assert_eq!(body.len(), count * 17 * 4, "the body holds exactly the vertices");
    body.chunks_exact(68)
        .map(|record| {
            let mut out = [0.0f32; 17];
            for (i, value) in record.chunks_exact(4).enumerate() {
                out[i] = f32::from_le_bytes([value[0], value[1], value[2], value[3]]);
            }
            out
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mapping_session_renders_and_exports_its_map() {
    let mut config = test_config();
    config.mapping.enabled = MappingMode::On;
    let server = start(config).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 24, 80, 60);
    let session = create_session_with(&mut client, source.as_ref(), "mapped", &fast()).await.unwrap();
    let report =
        stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert!(report.keyframes >= 1);

    // The session's world frame is its first camera.
    let pose = nalgebra::Isometry3::<f64>::identity();
    let camera = source.camera();
    let request = v1::RenderRequest {
        session_id: session.clone(),
        world_from_camera: Some(v1::Pose::from(&pose)),
        intrinsics: Some(scout_proto::convert::camera_to_proto(&camera)),
        width: camera.width,
        height: camera.height,
        outputs: vec![v1::RenderOutput::Rgb as i32, v1::RenderOutput::Depth as i32],
        encoding: v1::ImageEncoding::Png as i32,
        keyframe: None,
    };
    let render = client.render(request.clone()).await.unwrap().into_inner();
    let rgb = decode_color(&render.rgb, ColorEncoding::Png, camera.width, camera.height).unwrap();
    let lit = rgb.data.chunks(3).filter(|p| p.iter().any(|&c| c > 10)).count();
    assert!(lit * 2 > (camera.width * camera.height) as usize, "the map covers the first view: {lit} lit pixels");
    assert!(!render.depth.is_empty() && render.map_version > 0);

    // A novel view has no u_map; a bad size is refused.
    let mut u_map = request.clone();
    u_map.outputs = vec![v1::RenderOutput::UMap as i32];
    assert_eq!(client.render(u_map).await.unwrap_err().code(), Code::FailedPrecondition);
    let mut empty = request.clone();
    empty.width = 0;
    assert_eq!(client.render(empty).await.unwrap_err().code(), Code::InvalidArgument);

    // A keyframe's own view comes at the map's resolution, whatever the request's size says.
    let keyframe = v1::RenderRequest { keyframe: Some(0), width: 0, world_from_camera: None, ..request.clone() };
    let view = client.render(keyframe.clone()).await.unwrap().into_inner();
    assert!(view.width > 0 && view.height > 0 && view.width <= camera.width);
    decode_color(&view.rgb, ColorEncoding::Png, view.width, view.height).unwrap();
    assert!(client.render(v1::RenderRequest { keyframe: Some(999), ..keyframe }).await.is_err());

    let mut stream =
        client.export_map(v1::ExportMapRequest { session_id: session.clone() }).await.unwrap().into_inner();
    let mut bytes = Vec::new();
    while let Some(chunk) = stream.message().await.unwrap() {
        assert_eq!(chunk.offset as usize, bytes.len());
        bytes.extend_from_slice(&chunk.data);
        assert!(bytes.len() as u64 <= chunk.total_bytes);
    }
    let vertices = parse_ply(&bytes);
    assert!(!vertices.is_empty());
    assert!(vertices.iter().all(|v| v.iter().all(|x| x.is_finite())));
    // Gaussians come from depth within the sensor's 6 m range of the cameras near the origin.
    assert!(vertices.iter().all(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() < 8.0));
    // and most of them are in front of the first camera (+z).
    assert!(vertices.iter().filter(|v| v[2] > 0.0).count() * 10 > vertices.len() * 9);

    client.close_session(v1::CloseSessionRequest { session_id: session }).await.unwrap();
    server.shutdown().await.unwrap();
}
