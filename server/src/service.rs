//! The `scout.v1.ScoutService` gRPC implementation.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use scout_proto::v1;
use scout_proto::v1::scout_service_server::ScoutService;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::auth::Tenant;
use crate::config::BackpressurePolicy;
use crate::error::ServerError;
use crate::manager::SessionManager;
use crate::metrics::Metrics;
use crate::session::{RawFrame, SessionHandle};
use scout_slam::pipeline::FrameResult;

type ResponseStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// The service: thin request handling over the [`SessionManager`].
#[derive(Clone)]
pub struct ScoutApi {
    manager: Arc<SessionManager>,
    metrics: Metrics,
    shutdown: watch::Receiver<bool>,
}

impl ScoutApi {
    /// A service over `manager`; streams end when `shutdown` turns true.
    pub fn new(manager: Arc<SessionManager>, metrics: Metrics, shutdown: watch::Receiver<bool>) -> Self {
        Self { manager, metrics, shutdown }
    }
}

fn tenant<T>(request: &Request<T>) -> Result<String, Status> {
    request
        .extensions()
        .get::<Tenant>()
        .map(|t| t.0.clone())
        .ok_or_else(|| Status::internal("authentication layer did not run"))
}

/// ExportMap sends the PLY file in chunks of this many bytes.
const MAP_CHUNK_BYTES: usize = 1 << 20;

/// One item of a Track stream's ordered reply queue.
enum Pending {
    /// A queued frame's result, still being tracked.
    Frame(oneshot::Receiver<Result<v1::TrackUpdate, ServerError>>),
    /// The stream ends with this error after the frames before it.
    Fail(Status),
}

#[tonic::async_trait]
impl ScoutService for ScoutApi {
    async fn create_session(
        &self,
        request: Request<v1::CreateSessionRequest>,
    ) -> Result<Response<v1::Session>, Status> {
        let owner = tenant(&request)?;
        let info = self.manager.create(&owner, request.into_inner())?;
        tracing::info!(session = %info.id, tenant = %owner, "session created");
        Ok(Response::new(info.to_proto()))
    }

    async fn get_session(&self, request: Request<v1::GetSessionRequest>) -> Result<Response<v1::Session>, Status> {
        let owner = tenant(&request)?;
        let handle = self.manager.get(&owner, &request.get_ref().session_id)?;
        Ok(Response::new(handle.info().to_proto()))
    }

    async fn list_sessions(
        &self,
        request: Request<v1::ListSessionsRequest>,
    ) -> Result<Response<v1::ListSessionsResponse>, Status> {
        let owner = tenant(&request)?;
        let sessions = self.manager.list(&owner).iter().map(|info| info.to_proto()).collect();
        Ok(Response::new(v1::ListSessionsResponse { sessions }))
    }

    async fn close_session(
        &self,
        request: Request<v1::CloseSessionRequest>,
    ) -> Result<Response<v1::CloseSessionResponse>, Status> {
        let owner = tenant(&request)?;
        let (info, trajectory) = self.manager.close(&owner, &request.get_ref().session_id, "closed by client").await?;
        Ok(Response::new(v1::CloseSessionResponse {
            session: Some(info.to_proto()),
            trajectory: Some(trajectory_proto(&info.id, &trajectory, false)),
        }))
    }

    async fn finish_session(
        &self,
        request: Request<v1::FinishSessionRequest>,
    ) -> Result<Response<v1::FinishSessionResponse>, Status> {
        let owner = tenant(&request)?;
        let session_id = &request.get_ref().session_id;
        let (info, trajectory) = self
            .manager
            .finish(&owner, session_id)
            .instrument(tracing::info_span!("finish_session", session = %session_id))
            .await?;
        Ok(Response::new(v1::FinishSessionResponse {
            session: Some(info.to_proto()),
            trajectory: Some(trajectory_proto(&info.id, &trajectory, false)),
        }))
    }

    type TrackStream = ResponseStream<v1::TrackResponse>;

    async fn track(
        &self,
        request: Request<Streaming<v1::TrackRequest>>,
    ) -> Result<Response<Self::TrackStream>, Status> {
        let owner = tenant(&request)?;
        let mut inbound = request.into_inner();
        let first = inbound
            .message()
            .await?
            .ok_or_else(|| Status::invalid_argument("Track stream ended before its `start` message"))?;
        let start = match first.kind {
            Some(v1::track_request::Kind::Start(start)) => start,
            _ => return Err(Status::invalid_argument("the first Track message must be `start` naming the session")),
        };
        let handle = self.manager.get(&owner, &start.session_id)?;
        let (epoch, info) = handle.attach_stream().await?;
        let queue = self.manager.config().sessions.frame_queue;
        let policy = self.manager.config().sessions.backpressure;
        let max_message_bytes = self.manager.config().sessions.max_message_bytes;
        let (out_tx, out_rx) = mpsc::channel(queue.max(2));
        let ready = v1::TrackResponse {
            kind: Some(v1::track_response::Kind::Ready(v1::TrackReady {
                session_id: info.id.clone(),
                last_durable_sequence: info.last_durable_sequence,
                frames_tracked: info.frames_tracked,
            })),
        };
        out_tx.send(Ok(ready)).await.map_err(|_| Status::cancelled("client went away"))?;
        let (pending_tx, pending_rx) = mpsc::channel::<Pending>(queue);
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let span = tracing::info_span!("track", session = %handle.id, epoch);
        self.metrics.streams_active.inc();
        tokio::spawn(
            read_frames(
                inbound,
                handle.clone(),
                StreamLimits { epoch, policy, max_message_bytes },
                pending_tx,
                stop_rx,
                self.shutdown.clone(),
                self.metrics.clone(),
            )
            .instrument(span.clone()),
        );
        tokio::spawn(write_updates(pending_rx, out_tx, handle, epoch, stop_tx, self.metrics.clone()).instrument(span));
        Ok(Response::new(Box::pin(ReceiverStream::new(out_rx))))
    }

    async fn render(&self, request: Request<v1::RenderRequest>) -> Result<Response<v1::RenderResponse>, Status> {
        let owner = tenant(&request)?;
        let request = request.into_inner();
        let handle = self.manager.get(&owner, &request.session_id)?;
        let span = tracing::debug_span!("render", session = %handle.id, width = request.width, height = request.height);
        async move {
            handle.map()?;
            let (camera, world_from_camera, outputs, encoding) =
                render_request(&request, self.manager.config().mapping.max_render_pixels)?;
            let (view, map_version) = handle.render(camera, world_from_camera.inverse()).await?;
            Ok(Response::new(render_response(&view, map_version, &outputs, encoding)?))
        }
        .instrument(span)
        .await
        .map_err(|e: ServerError| e.into())
    }

    async fn get_trajectory(
        &self,
        request: Request<v1::GetTrajectoryRequest>,
    ) -> Result<Response<v1::Trajectory>, Status> {
        let owner = tenant(&request)?;
        let request = request.into_inner();
        let handle = self.manager.get(&owner, &request.session_id)?;
        Ok(Response::new(trajectory_proto(&handle.id, &handle.trajectory(), request.keyframes_only)))
    }

    type ExportMapStream = ResponseStream<v1::MapChunk>;

    async fn export_map(
        &self,
        request: Request<v1::ExportMapRequest>,
    ) -> Result<Response<Self::ExportMapStream>, Status> {
        let owner = tenant(&request)?;
        let handle = self.manager.get(&owner, &request.get_ref().session_id)?;
        let bytes = handle.export_ply().instrument(tracing::debug_span!("export_map", session = %handle.id)).await?;
        let total_bytes = bytes.len() as u64;
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            for (i, chunk) in bytes.chunks(MAP_CHUNK_BYTES).enumerate() {
                let message = v1::MapChunk { offset: (i * MAP_CHUNK_BYTES) as u64, total_bytes, data: chunk.to_vec() };
                if tx.send(Ok(message)).await.is_err() {
                    return; // the client went away
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type WatchSessionStream = ResponseStream<v1::SessionEvent>;

    async fn watch_session(
        &self,
        request: Request<v1::WatchSessionRequest>,
    ) -> Result<Response<Self::WatchSessionStream>, Status> {
        let owner = tenant(&request)?;
        let wanted = request.into_inner().session_id;
        if !wanted.is_empty() {
            self.manager.get(&owner, &wanted)?;
        }
        let mut events = self.manager.subscribe();
        let (tx, rx) = mpsc::channel(64);
        let mut shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            loop {
                let received = tokio::select! {
                    received = events.recv() => received,
                    _ = shutdown.wait_for(|down| *down) => break,
                };
                let owned = match received {
                    Ok(owned) => owned,
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(skipped)) => {
                        tracing::debug!(skipped, "watcher fell behind; events skipped");
                        continue;
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
                };
                let relevant = owned.owner == owner && (wanted.is_empty() || wanted == owned.event.session_id);
                if relevant && tx.send(Ok(owned.event)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

/// The proto trajectory of a session's frame results.
fn trajectory_proto(session_id: &str, results: &[FrameResult], keyframes_only: bool) -> v1::Trajectory {
    let points = results
        .iter()
        .filter(|r| !keyframes_only || r.is_keyframe)
        .map(|r| v1::TrajectoryPoint {
            sequence: r.sequence,
            timestamp_s: r.timestamp_s,
            world_from_camera: Some(v1::Pose::from(&r.world_from_camera)),
            is_keyframe: r.is_keyframe,
        })
        .collect();
    v1::Trajectory { session_id: session_id.to_string(), points }
}

/// Per-stream settings of [`read_frames`].
struct StreamLimits {
    epoch: u64,
    policy: BackpressurePolicy,
    max_message_bytes: usize,
}

/// Reads frames off the stream into the session, in order, until the client half-closes, an
/// error occurs, the writer stops, or the server shuts down.
async fn read_frames(
    mut inbound: Streaming<v1::TrackRequest>,
    handle: SessionHandle,
    limits: StreamLimits,
    pending: mpsc::Sender<Pending>,
    mut stop: oneshot::Receiver<()>,
    mut shutdown: watch::Receiver<bool>,
    metrics: Metrics,
) {
    let StreamLimits { epoch, policy, max_message_bytes } = limits;
    loop {
        let message = tokio::select! {
            message = inbound.message() => Some(message),
            _ = &mut stop => return,
            _ = shutdown.wait_for(|down| *down) => None,
        };
        let Some(message) = message else {
            let last = handle.info().last_durable_sequence;
            let status = Status::unavailable(format!(
                "server shutting down; reconnect and continue after sequence {}",
                last.map_or_else(|| "none".to_string(), |s| s.to_string())
            ));
            let _ = pending.send(Pending::Fail(status)).await;
            return;
        };
        let item = match message {
            Ok(None) => return,
            Ok(Some(v1::TrackRequest { kind: Some(v1::track_request::Kind::Frame(frame)) })) => {
                let raw = RawFrame { frame, received: Instant::now() };
                let queued = match policy {
                    BackpressurePolicy::Block => handle.send_frame(raw, epoch).await,
                    BackpressurePolicy::Reject => handle.try_send_frame(raw, epoch),
                };
                match queued {
                    Ok(reply) => Pending::Frame(reply),
                    Err(error) => {
                        if matches!(error, ServerError::ResourceExhausted(_)) {
                            metrics.frames.with_label_values(&["refused"]).inc();
                        }
                        Pending::Fail(error.into())
                    }
                }
            }
            Ok(Some(_)) => Pending::Fail(Status::invalid_argument("only frames may follow `start` in a Track stream")),
            Err(status) => Pending::Fail(inbound_error(status, max_message_bytes)),
        };
        let is_fail = matches!(item, Pending::Fail(_));
        if pending.send(item).await.is_err() || is_fail {
            return;
        }
    }
}

/// Inbound stream errors, with the oversized-message case made explicit.
fn inbound_error(status: Status, max_message_bytes: usize) -> Status {
    if status.message().contains("message length too large") {
        Status::resource_exhausted(format!(
            "frame message exceeds the server's limit of {max_message_bytes} bytes (sessions.max_message_bytes): \
             send smaller images or compress them ({})",
            status.message()
        ))
    } else {
        status
    }
}

/// Sends each frame's update in order; ends the stream at the first error.
async fn write_updates(
    mut pending: mpsc::Receiver<Pending>,
    out: mpsc::Sender<Result<v1::TrackResponse, Status>>,
    handle: SessionHandle,
    epoch: u64,
    stop: oneshot::Sender<()>,
    metrics: Metrics,
) {
    while let Some(item) = pending.recv().await {
        let outcome = match item {
            Pending::Frame(reply) => match reply.await {
                Ok(Ok(update)) => Ok(v1::TrackResponse { kind: Some(v1::track_response::Kind::Update(update)) }),
                Ok(Err(error)) => Err(Status::from(error)),
                Err(_) => Err(Status::unavailable("session closed while the frame was queued")),
            },
            Pending::Fail(status) => Err(status),
        };
        let failed = outcome.is_err();
        if let Err(status) = &outcome {
            tracing::info!(code = ?status.code(), message = status.message(), "track stream ends with error");
        }
        if out.send(outcome).await.is_err() || failed {
            break;
        }
    }
    drop(stop);
    handle.detach_stream(epoch);
    metrics.streams_active.dec();
}

/// A validated Render request: camera, pose, outputs (RGB when none are named), encoding.
fn render_request(
    request: &v1::RenderRequest,
    max_pixels: u64,
) -> Result<
    (scout_slam::geom::PinholeCamera, nalgebra::Isometry3<f64>, Vec<v1::RenderOutput>, v1::ImageEncoding),
    ServerError,
> {
    let pixels = u64::from(request.width) * u64::from(request.height);
    if pixels == 0 || pixels > max_pixels {
        return Err(ServerError::InvalidArgument(format!(
            "render size {}x{} must be non-empty and at most {max_pixels} pixels (mapping.max_render_pixels)",
            request.width, request.height
        )));
    }
    let camera = scout_proto::convert::camera_from_proto(request.intrinsics.as_ref(), request.width, request.height)?;
    let pose = request
        .world_from_camera
        .as_ref()
        .ok_or(scout_proto::convert::ConversionError::MissingField("world_from_camera"))?;
    let world_from_camera = nalgebra::Isometry3::<f64>::try_from(pose)?;
    let mut outputs = Vec::new();
    for &raw in &request.outputs {
        match v1::RenderOutput::try_from(raw) {
            Ok(v1::RenderOutput::Unspecified) | Err(_) => {
                return Err(ServerError::InvalidArgument(format!("unknown render output {raw}")));
            }
            Ok(output) => outputs.push(output),
        }
    }
    if outputs.is_empty() {
        outputs.push(v1::RenderOutput::Rgb);
    }
    let encoding = match v1::ImageEncoding::try_from(request.encoding) {
        Ok(v1::ImageEncoding::Unspecified) => v1::ImageEncoding::Png,
        Ok(encoding) => encoding,
        Err(_) => return Err(ServerError::InvalidArgument(format!("unknown image encoding {}", request.encoding))),
    };
    Ok((camera, world_from_camera, outputs, encoding))
}

/// Encodes the requested outputs of a render. A novel view has no features for MUNet, so its
/// `u_map` is not available and asking for it is an error that says so.
fn render_response(
    view: &scout_slam::map::RenderedView,
    map_version: u64,
    outputs: &[v1::RenderOutput],
    encoding: v1::ImageEncoding,
) -> Result<v1::RenderResponse, ServerError> {
    use scout_slam::image::decode::{encode_png_rgb, encode_png_u16};
    let mut response = v1::RenderResponse { map_version, ..Default::default() };
    let (w, h) = (view.color.width, view.color.height);
    for output in outputs {
        match output {
            v1::RenderOutput::Rgb => {
                response.rgb = if encoding == v1::ImageEncoding::Raw {
                    view.color.data.clone()
                } else {
                    encode_png_rgb(&view.color)?
                };
            }
            v1::RenderOutput::Depth => {
                response.depth = if encoding == v1::ImageEncoding::Raw {
                    view.depth_m.data.iter().flat_map(|d| d.to_le_bytes()).collect()
                } else {
                    let mm: Vec<u16> =
                        view.depth_m.data.iter().map(|d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
                    encode_png_u16(w, h, &mm)?
                };
            }
            v1::RenderOutput::UMap => {
                let u = view.u_map.as_ref().ok_or_else(|| {
                    ServerError::FailedPrecondition(
                        "u_map exists only for keyframe views (MUNet needs the view's features); ask for RGB or depth"
                            .into(),
                    )
                })?;
                response.u_map = if encoding == v1::ImageEncoding::Raw {
                    u.data.iter().flat_map(|v| v.to_le_bytes()).collect()
                } else {
                    scout_proto::convert::pixel_map(u, v1::MapEncoding::Png8)?.data
                };
            }
            v1::RenderOutput::Unspecified => {}
        }
    }
    Ok(response)
}
