//! Prometheus metrics of the server and the `/metrics` HTTP endpoint.

use std::net::SocketAddr;

use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry, TextEncoder,
};

/// Every metric the server exports, registered in one registry.
#[derive(Clone)]
pub struct Metrics {
    registry: Registry,
    /// Frames handled, by result (`tracked`, `rejected` as invalid, `refused` by backpressure,
    /// `refused_quota` by the session's `max_fps`).
    pub frames: IntCounterVec,
    /// Time from a frame's arrival at its session to its pose, seconds.
    pub frame_latency: HistogramVec,
    /// The BA tracker's time per frame by stage (`prepare`, `uncertainty`, `motion`,
    /// `refinement`, `keyframe`), seconds; see [`Metrics::observe_stages`].
    pub tracking_stage: HistogramVec,
    /// Open sessions: with a shared checkpoint directory, the sessions this server owns.
    pub sessions_active: IntGauge,
    /// Sessions resumed from a shared checkpoint directory on the first call naming them.
    pub sessions_resumed: IntCounter,
    /// Sessions checkpointed and released at shutdown for another server (or the next start)
    /// to resume.
    pub sessions_drained: IntCounter,
    /// Calls refused because another live server owns the session they name (UNAVAILABLE).
    pub sessions_owned_elsewhere: IntCounter,
    /// Sessions opened, by outcome (`created`, `refused` by the session limit, `refused_memory`
    /// by the memory budget, `refused_quota` by a tenant quota).
    pub sessions_created: IntCounterVec,
    /// Open Track streams.
    pub streams_active: IntGauge,
    /// Jobs waiting in the compute scheduler, by priority class.
    pub scheduler_queue_depth: IntGaugeVec,
    /// Time jobs waited in the scheduler before running, seconds, by class.
    pub scheduler_wait: HistogramVec,
    /// Compute time of finished jobs, seconds, by class.
    pub scheduler_run: HistogramVec,
    /// Compute time per session, microseconds, by class.
    pub session_compute_us: IntCounterVec,
    /// The device memory budget sessions are admitted against, bytes.
    pub device_memory_budget_bytes: IntGauge,
    /// Device memory reserved by open sessions (their estimates), bytes.
    pub device_memory_reserved_bytes: IntGauge,
    /// Session checkpoint time, seconds, by step (`serialise` in the engine job, `write` to disk).
    pub checkpoint_seconds: HistogramVec,
    /// Bytes of session checkpoints written.
    pub checkpoint_bytes: IntCounter,
    /// Checkpoint or journal writes that failed.
    pub checkpoint_failures: IntCounter,
    /// Sessions whose engine failed (a panic in an engine job): they stay listed as FAILED.
    pub sessions_failed: IntCounter,
    /// The server process's resident memory, bytes (read from /proc at every scrape; Linux).
    pub resident_memory_bytes: IntGauge,
    /// Requests refused by a tenant quota, by quota (`max_sessions`, `max_fps`,
    /// `max_concurrent_renders`, `max_reserved_memory_mb`).
    pub quota_refusals: IntCounterVec,
}

impl Metrics {
    /// Creates and registers all metrics.
    pub fn new() -> Result<Self, prometheus::Error> {
        let registry = Registry::new_custom(Some("scout".into()), None)?;
        let latency_buckets = vec![0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];
        let frames = IntCounterVec::new(Opts::new("frames_total", "Frames handled, by result"), &["result"])?;
        let frame_latency = HistogramVec::new(
            HistogramOpts::new("frame_latency_seconds", "Frame arrival to pose").buckets(latency_buckets.clone()),
            &["input"],
        )?;
        let tracking_stage = HistogramVec::new(
            HistogramOpts::new("tracking_stage_seconds", "BA tracker time per frame, by stage")
                .buckets(latency_buckets.clone()),
            &["stage"],
        )?;
        registry.register(Box::new(tracking_stage.clone()))?;
        let sessions_active = IntGauge::new("sessions_active", "Open sessions (shared checkpoints: owned here)")?;
        let sessions_resumed =
            IntCounter::new("sessions_resumed_total", "Sessions resumed from shared checkpoints on first contact")?;
        let sessions_drained =
            IntCounter::new("sessions_drained_total", "Sessions checkpointed and released at shutdown")?;
        let sessions_owned_elsewhere =
            IntCounter::new("sessions_owned_elsewhere_total", "Calls refused: another live server owns the session")?;
        registry.register(Box::new(sessions_resumed.clone()))?;
        registry.register(Box::new(sessions_drained.clone()))?;
        registry.register(Box::new(sessions_owned_elsewhere.clone()))?;
        let sessions_created =
            IntCounterVec::new(Opts::new("sessions_created_total", "Session creations, by outcome"), &["outcome"])?;
        let streams_active = IntGauge::new("track_streams_active", "Open Track streams")?;
        let scheduler_queue_depth =
            IntGaugeVec::new(Opts::new("scheduler_queue_depth", "Jobs waiting, by priority class"), &["class"])?;
        let scheduler_wait = HistogramVec::new(
            HistogramOpts::new("scheduler_wait_seconds", "Queue wait before a job runs")
                .buckets(latency_buckets.clone()),
            &["class"],
        )?;
        let scheduler_run = HistogramVec::new(
            HistogramOpts::new("scheduler_run_seconds", "Compute time of a job").buckets(latency_buckets),
            &["class"],
        )?;
        let session_compute_us = IntCounterVec::new(
            Opts::new("session_compute_microseconds_total", "Compute time per session and class"),
            &["session", "class"],
        )?;
        let device_memory_budget_bytes =
            IntGauge::new("device_memory_budget_bytes", "Device memory budget for session admission")?;
        let device_memory_reserved_bytes =
            IntGauge::new("device_memory_reserved_bytes", "Device memory reserved by open sessions' estimates")?;
        registry.register(Box::new(device_memory_budget_bytes.clone()))?;
        registry.register(Box::new(device_memory_reserved_bytes.clone()))?;
        let checkpoint_seconds = HistogramVec::new(
            HistogramOpts::new("checkpoint_seconds", "Session checkpoint time, by step")
                .buckets(vec![0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5]),
            &["step"],
        )?;
        let checkpoint_bytes = IntCounter::new("checkpoint_bytes_total", "Bytes of session checkpoints written")?;
        let checkpoint_failures =
            IntCounter::new("checkpoint_failures_total", "Checkpoint or journal writes that failed")?;
        registry.register(Box::new(checkpoint_seconds.clone()))?;
        registry.register(Box::new(checkpoint_bytes.clone()))?;
        registry.register(Box::new(checkpoint_failures.clone()))?;
        let sessions_failed = IntCounter::new("sessions_failed_total", "Sessions whose engine failed")?;
        registry.register(Box::new(sessions_failed.clone()))?;
        let resident_memory_bytes =
            IntGauge::new("process_resident_memory_bytes", "Resident memory of the server process")?;
        registry.register(Box::new(resident_memory_bytes.clone()))?;
        let quota_refusals =
            IntCounterVec::new(Opts::new("quota_refusals_total", "Requests refused by a tenant quota"), &["quota"])?;
        registry.register(Box::new(quota_refusals.clone()))?;
        registry.register(Box::new(frames.clone()))?;
        registry.register(Box::new(frame_latency.clone()))?;
        registry.register(Box::new(sessions_active.clone()))?;
        registry.register(Box::new(sessions_created.clone()))?;
        registry.register(Box::new(streams_active.clone()))?;
        registry.register(Box::new(scheduler_queue_depth.clone()))?;
        registry.register(Box::new(scheduler_wait.clone()))?;
        registry.register(Box::new(scheduler_run.clone()))?;
        registry.register(Box::new(session_compute_us.clone()))?;
        Ok(Self {
            registry,
            frames,
            frame_latency,
            tracking_stage,
            sessions_active,
            sessions_resumed,
            sessions_drained,
            sessions_owned_elsewhere,
            sessions_created,
            streams_active,
            scheduler_queue_depth,
            scheduler_wait,
            scheduler_run,
            session_compute_us,
            device_memory_budget_bytes,
            device_memory_reserved_bytes,
            checkpoint_seconds,
            checkpoint_bytes,
            checkpoint_failures,
            sessions_failed,
            resident_memory_bytes,
            quota_refusals,
        })
    }

    /// Records one frame's stage times (the odometry reports none).
    pub fn observe_stages(&self, stages: &scout_slam::pipeline::StageTimes) {
        for (stage, ms) in stages.named() {
            self.tracking_stage.with_label_values(&[stage]).observe(ms / 1e3);
        }
    }

    /// The metrics in Prometheus text exposition format.
    pub fn render(&self) -> String {
        if let Some(bytes) = resident_bytes() {
            self.resident_memory_bytes.set(bytes);
        }
        let mut buffer = Vec::new();
        if let Err(e) = TextEncoder::new().encode(&self.registry.gather(), &mut buffer) {
            return format!("# error encoding metrics: {e}\n");
        }
        String::from_utf8_lossy(&buffer).into_owned()
    }
}

/// `VmRSS` of this process from `/proc/self/status`, bytes; `None` where there is no such file.
fn resident_bytes() -> Option<i64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: i64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Serves `GET /metrics` on `addr` until `shutdown` resolves.
pub async fn serve(
    metrics: Metrics,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let metrics = metrics.clone();
            async move { ([(http::header::CONTENT_TYPE, "text/plain; version=0.0.4")], metrics.render()) }
        }),
    );
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await
}

/// Binds the metrics listener (separate from [`serve`] so bind errors surface at start-up).
pub async fn bind(addr: SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr).await
}
