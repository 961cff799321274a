//! Server configuration: one TOML file, `SCOUT_*` environment overrides, then CLI flags.
//!
//! Precedence, lowest to highest: built-in defaults, the TOML file, environment variables,
//! `--set key=value` and dedicated flags. Every key of the file can be overridden by an
//! environment variable named `SCOUT_` + the dotted key upper-cased with dots as underscores:
//! `sessions.idle_timeout_s` ← `SCOUT_SESSIONS_IDLE_TIMEOUT_S`.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;

use scout_slam::gpu::RasterizerChoice;
pub use scout_slam::uncertainty::confidence::ConfidenceRule;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A configuration that could not be loaded.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The TOML did not parse or did not match the schema.
    #[error("invalid config: {0}")]
    Invalid(String),
    /// An override named a key that does not exist.
    #[error("unknown config key `{0}` (see `scout-server --print-config` for every key)")]
    UnknownKey(String),
}

/// What happens when a client sends frames faster than its session's engine tracks them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackpressurePolicy {
    /// Stop reading the stream until the queue has room: HTTP/2 flow control slows the sender.
    Block,
    /// End the stream with RESOURCE_EXHAUSTED when the queue is full.
    Reject,
}

/// When a session's journal reaches the disk (`checkpoints.fsync`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FsyncPolicy {
    /// Checkpoints are synced; journal records are written to the OS before each update (they
    /// survive a crash of the server, not of the machine). The default.
    #[default]
    Checkpoint,
    /// Every journal record is synced before its update is sent: frames survive a power loss,
    /// at the cost of one disk flush per frame (BENCHMARKS.md).
    Frame,
}

/// The whole server configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// gRPC (and gRPC-Web) listen address.
    pub listen: String,
    /// Prometheus `/metrics` listen address; empty disables the metrics endpoint.
    pub metrics_listen: String,
    /// This server's name among the servers behind one proxy (`SCOUT_POD_NAME`; Kubernetes:
    /// the pod's name): sent as `x-scout-pod` and recorded as a session's owner in a shared
    /// checkpoint directory. Empty: the host name.
    pub pod_name: String,
    /// Session limits and stream behaviour.
    pub sessions: SessionsConfig,
    /// The shared compute scheduler.
    pub scheduler: SchedulerConfig,
    /// Which pipeline sessions run by default (SCOUT-SLAM unless set otherwise).
    pub pipeline: PipelineSection,
    /// The `scout` profile's bundle-adjustment tracker (sessions may override these).
    pub tracker: TrackerConfig,
    /// The `fast` profile's dense odometry (sessions may override these).
    pub odometry: OdometrySection,
    /// Uncertainty-weighted bundle adjustment.
    pub uncertainty: UncertaintyConfig,
    /// Learned models over ONNX Runtime (each optional).
    pub models: ModelsConfig,
    /// 3DGS mapping of sessions.
    pub mapping: MappingConfig,
    /// Authentication.
    pub auth: AuthConfig,
    /// What one tenant may use (the tenants file may override these per tenant).
    pub quotas: QuotasConfig,
    /// Shutdown behaviour.
    pub shutdown: ShutdownConfig,
    /// Session checkpoints on disk (restart recovery).
    pub checkpoints: CheckpointsConfig,
    /// The browser page, served on the gRPC port.
    pub web: WebConfig,
    /// TLS on the gRPC port (and client certificates).
    pub tls: TlsConfig,
}

/// Session limits and stream behaviour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SessionsConfig {
    /// Sessions open at once across all tenants; more are refused with RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// A session with no stream and no request for this long is closed.
    pub idle_timeout_s: u64,
    /// Frames buffered per session between the stream and the engine.
    pub frame_queue: usize,
    /// What to do when that queue is full.
    pub backpressure: BackpressurePolicy,
    /// Largest accepted gRPC message, bytes (one frame must fit).
    pub max_message_bytes: usize,
    /// An HTTP/2 ping on every connection this often (seconds), so a client that vanished
    /// without closing its connection (power loss, a dropped network) is noticed.
    pub keepalive_interval_s: u64,
    /// A connection whose ping is not answered within this many seconds is closed, and its
    /// streams (a session's Track stream) are freed.
    pub keepalive_timeout_s: u64,
}

/// The shared compute scheduler.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SchedulerConfig {
    /// Engine jobs that run at the same time (one worker thread each).
    pub max_concurrent: usize,
    /// Deficit round-robin quantum, milliseconds of compute a session may use per round.
    pub quantum_ms: f64,
    /// Memory sessions may reserve on the compute device, MiB: each session reserves its
    /// estimate at creation and one that does not fit is refused with RESOURCE_EXHAUSTED. 0
    /// derives it (see `budget.rs`: a GPU default, or the CPU path's).
    pub device_memory_budget_mb: u64,
}

/// The pipeline a session runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    /// SCOUT-SLAM: the bundle-adjustment tracker with dual uncertainty (and mapping where
    /// enabled). The default.
    #[default]
    Scout,
    /// Dense direct RGB-D odometry, frame to keyframe: fast, no uncertainty, not SCOUT-SLAM.
    /// Needs depth (RGB sessions always run `scout`).
    Fast,
}

impl Profile {
    /// The profile's name as configs and flags spell it.
    pub fn as_str(self) -> &'static str {
        match self {
            Profile::Scout => "scout",
            Profile::Fast => "fast",
        }
    }
}

impl std::str::FromStr for Profile {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        match text {
            "scout" => Ok(Profile::Scout),
            "fast" => Ok(Profile::Fast),
            other => {
                Err(format!("unknown profile {other:?}: use `scout` (SCOUT-SLAM, the default) or `fast` (odometry)"))
            }
        }
    }
}

/// `[pipeline]`: what sessions run when they do not say.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineSection {
    /// `scout` (SCOUT-SLAM, default) or `fast` (the odometry). A server set to `fast` refuses
    /// sessions that ask for `scout`.
    pub profile: Profile,
}

/// `[tracker]`: the `scout` profile's bundle-adjustment tracker (docs/DESIGN.md §4.4). Sessions may
/// override every key (CreateSession `pipeline.tracker`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// Mean flow to the last keyframe, in pixels of the 1/8 BA grid, above which a frame is a
    /// keyframe candidate.
    pub keyframe_flow_px: f64,
    /// A keyframe candidate is forced after this many frames without one.
    pub max_frames_between_keyframes: u32,
    /// Keyframes in the local BA window.
    pub window: u32,
    /// Motion-only BA iterations per frame.
    pub motion_iterations: u32,
    /// Image pyramid levels of the flow measurement.
    pub pyramid_levels: u32,
    /// Depth beyond this range (metres) is not used as a prior.
    pub max_depth_m: f64,
    /// RGB-D: after the flow-based solve, refine each frame's pose against the newest keyframe by
    /// dense photometric and depth alignment at the processing size (kept only when it
    /// converged and moved the pose by less than 3 cm and 0.03 rad). On by default.
    pub photometric_refinement: bool,
}

/// `[odometry]`: the `fast` profile's dense odometry. Sessions may override every key
/// (CreateSession `tracker`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometrySection {
    /// Mean induced flow (input pixels) above which a frame becomes a keyframe.
    pub keyframe_flow_px: f64,
    /// Depth beyond this range (metres) is ignored.
    pub max_depth_m: f64,
    /// Coarse-to-fine pyramid levels.
    pub pyramid_levels: u32,
    /// Gauss–Newton iterations per level.
    pub iterations_per_level: u32,
}

/// Whether sessions map: `auto` (the default) maps every session where a real GPU adapter is
/// found and maps only sessions that ask for it otherwise; `on` maps every session unless it
/// asks not to; `off` forbids mapping (a session that asks for it is refused). TOML accepts
/// `true` / `false` for `on` / `off`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MappingMode {
    /// On with a real GPU, on request otherwise.
    #[default]
    Auto,
    /// Every session maps unless it asks not to.
    On,
    /// No session maps.
    Off,
}

impl MappingMode {
    fn as_str(self) -> &'static str {
        match self {
            MappingMode::Auto => "auto",
            MappingMode::On => "on",
            MappingMode::Off => "off",
        }
    }
}

impl Serialize for MappingMode {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for MappingMode {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Flag(bool),
            Word(String),
        }
        match Raw::deserialize(deserializer)? {
            Raw::Flag(true) => Ok(MappingMode::On),
            Raw::Flag(false) => Ok(MappingMode::Off),
            Raw::Word(word) => match word.as_str() {
                "auto" => Ok(MappingMode::Auto),
                "on" | "true" => Ok(MappingMode::On),
                "off" | "false" => Ok(MappingMode::Off),
                other => Err(serde::de::Error::custom(format!(
                    "mapping.enabled = {other:?}: use \"auto\" (on with a real GPU), true or false"
                ))),
            },
        }
    }
}

/// 3DGS mapping (docs/DESIGN.md §4.6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingConfig {
    /// Which sessions map (a mapping thread per session, fed keyframes by its tracker):
    /// `auto` (default: every session where a real GPU adapter is found, on request
    /// otherwise; on a CPU the `cpu` preset needs seconds per keyframe), `true`, or `false`
    /// (mapping forbidden).
    pub enabled: MappingMode,
    /// Keyframes and pose updates queued per session for its mapper; a keyframe that finds the
    /// queue full is left out of the map (unless `wait_for_mapper`).
    pub inbox: usize,
    /// Block a session's tracker while its mapper's queue is full, so every keyframe is mapped
    /// (offline runs and tests; off by default: live sessions never stall on their mapper).
    pub wait_for_mapper: bool,
    /// The mapper's preset: `auto` (default: `paper` on a real GPU, `cpu` otherwise), `paper`
    /// or `cpu`. Sessions may choose their own.
    pub preset: MapperPresetSetting,
    /// The rasteriser: `auto` (default: a real GPU when there is one, else the fast CPU
    /// path), `gpu` (the default wgpu adapter, lavapipe included; sessions fail to start
    /// without one), `cpu` (the fast CPU path) or `reference` (the `f64` CPU reference, for
    /// comparisons: many times slower).
    pub rasterizer: RasterizerChoice,
    /// Largest Render request, pixels (width × height).
    pub max_render_pixels: u64,
}

/// A mapper preset by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapperPresetChoice {
    /// The paper's settings, for a real GPU.
    Paper,
    /// Reduced resolution and iterations for the CPU rasteriser.
    Cpu,
}

/// `mapping.preset`: a preset, or `auto`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum MapperPresetSetting {
    /// `paper` on a real GPU, `cpu` otherwise.
    #[default]
    Auto,
    /// Always `paper`.
    Paper,
    /// Always `cpu`.
    Cpu,
}

impl MapperPresetSetting {
    /// The preset it names, `None` for `auto`.
    pub fn choice(self) -> Option<MapperPresetChoice> {
        match self {
            MapperPresetSetting::Auto => None,
            MapperPresetSetting::Paper => Some(MapperPresetChoice::Paper),
            MapperPresetSetting::Cpu => Some(MapperPresetChoice::Cpu),
        }
    }
}

impl Default for MappingConfig {
    fn default() -> Self {
        Self {
            enabled: MappingMode::Auto,
            inbox: 16,
            wait_for_mapper: false,
            preset: MapperPresetSetting::Auto,
            rasterizer: RasterizerChoice::Auto,
            max_render_pixels: 4096 * 4096,
        }
    }
}

/// Uncertainty-weighted bundle adjustment (docs/DESIGN.md §4.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UncertaintyConfig {
    /// Weight BA residuals by the confidence from `u_track` (MUNet + TUA on keyframe features),
    /// the default; false gives every pixel weight 1 and refuses sessions that ask for it.
    pub enabled: bool,
    /// How `u_track` becomes a weight: `code` (the SCOUT code's rule, default) or `paper`
    /// (`clamp(1/u², ε, 1)`).
    pub confidence: ConfidenceRule,
}

/// Learned models. An empty path means "not configured", and the engine falls back: the classical
/// feature descriptor instead of DINOv2, scale-free monocular tracking instead of a depth network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsConfig {
    /// `libonnxruntime.so` (from the `onnxruntime` PyPI wheel); empty uses `ORT_DYLIB_PATH`.
    pub onnxruntime_library: String,
    /// DINOv2 ViT-S/14 ONNX file made by `tools/export_dinov2.py`.
    pub dinov2: String,
    /// Metric depth ONNX file made by `tools/export_metric3d.py`, used by RGB (monocular) sessions.
    pub metric_depth: String,
}

impl Default for UncertaintyConfig {
    fn default() -> Self {
        Self { enabled: true, confidence: ConfidenceRule::Code }
    }
}

/// Authentication: bearer tokens mapped to tenants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AuthConfig {
    /// When false every caller is the tenant `default_tenant`.
    pub enabled: bool,
    /// The tenant of every caller when auth is off.
    pub default_tenant: String,
    /// The tenants file (`crate::tenants`): tenants, the SHA-256 hashes of their tokens and their
    /// quota overrides, written by `scout-server tenant add`. Empty: none. Cannot be combined
    /// with `tokens`.
    pub tenants_file: String,
    /// Deprecated: `token = "tenant"` pairs in plain text, sent by clients as
    /// `authorization: Bearer <token>`. Use `tenants_file`.
    pub tokens: BTreeMap<String, String>,
}

/// `[quotas]`: what one tenant may use, unless its entry in the tenants file says otherwise. A
/// request over a quota is refused with RESOURCE_EXHAUSTED naming it (`crate::quotas`). With auth
/// off every caller is the one default tenant, so these bound the whole server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuotasConfig {
    /// Sessions one tenant may have open (`sessions.max_sessions` still bounds all tenants; with
    /// auth off every caller is `auth.default_tenant`, so this caps the whole server).
    pub max_sessions: usize,
    /// Frames per second one session may send, with bursts of up to a second's worth; a frame
    /// beyond it ends the Track stream with RESOURCE_EXHAUSTED.
    pub max_fps: u32,
    /// Render calls one tenant may have running at once.
    pub max_concurrent_renders: usize,
    /// Memory one tenant's open sessions may reserve (their estimates, as counted against
    /// `scheduler.device_memory_budget_mb`), MiB.
    pub max_reserved_memory_mb: u64,
}

impl Default for QuotasConfig {
    fn default() -> Self {
        Self { max_sessions: 32, max_fps: 120, max_concurrent_renders: 2, max_reserved_memory_mb: 4096 }
    }
}

impl QuotasConfig {
    /// The highest `max_fps` accepted: more than any camera, and the token bucket stays exact.
    pub const MAX_FPS: u32 = 10_000;

    /// Checks the values against their ranges; `prefix` names where they came from
    /// (`quotas`, or a tenant's entry in the tenants file).
    pub fn check(&self, prefix: &str) -> Result<(), String> {
        in_range(&format!("{prefix}.max_fps"), f64::from(self.max_fps), 1.0, f64::from(Self::MAX_FPS))
    }
}

/// Session checkpoints: a directory per session with its trajectory, tracker state, networks
/// and map, so a restarted server resumes its sessions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointsConfig {
    /// Where sessions checkpoint; empty turns checkpoints off (sessions end with the server).
    pub dir: String,
    /// A checkpoint every this many keyframes (and at the first frame and at shutdown); frames
    /// in between are durable through a per-frame journal.
    pub every_keyframes: usize,
    /// `checkpoint` (default) or `frame`: whether each journal record is synced to disk.
    pub fsync: FsyncPolicy,
    /// Several servers share `dir` (a volume every pod mounts): each session is owned by one
    /// server at a time (a lock on its directory), a server resumes a session on the first
    /// call that names it instead of restoring every session at start, and shutdown leaves
    /// each session checkpointed and released for another server to resume.
    pub shared: bool,
}

impl Default for CheckpointsConfig {
    fn default() -> Self {
        Self { dir: String::new(), every_keyframes: 1, fsync: FsyncPolicy::Checkpoint, shared: false }
    }
}

/// Shutdown behaviour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShutdownConfig {
    /// After SIGTERM, the time in which streams finish their queued frames and sessions close
    /// (or are checkpointed); what is still running when it ends is dropped and the server
    /// exits.
    pub grace_s: u64,
}

/// `[web]`: the browser page (`web/`, built by `npm --prefix web ci && npm --prefix web run
/// build`), served with GET on the gRPC-Web port.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WebConfig {
    /// Directory of the built page. A relative path is tried from the working directory, then
    /// from the source checkout the server was built in; empty serves no page.
    pub dir: String,
}

impl Default for WebConfig {
    fn default() -> Self {
        Self { dir: "web/dist".into() }
    }
}

/// `[tls]`: TLS on the gRPC port (gRPC, gRPC-Web and the page alike), optionally with client
/// certificates. The files are PEM and are read again on SIGHUP. The metrics port stays plain.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TlsConfig {
    /// The server's certificate chain (leaf first); empty serves plaintext.
    pub cert_path: String,
    /// The private key of that certificate (PKCS#8, PKCS#1 or SEC1).
    pub key_path: String,
    /// CA certificates clients must present a certificate from (mTLS); empty asks for none.
    pub client_ca_path: String,
    /// `"subject CN" = "tenant"`: a verified client certificate whose subject common name is listed
    /// authenticates its calls as that tenant. Needs `client_ca_path`.
    pub client_tenants: BTreeMap<String, String>,
    /// Serve plaintext on a non-loopback `listen` address (behind a TLS-terminating proxy, or on
    /// a trusted network) instead of refusing to start.
    pub allow_plaintext_non_loopback: bool,
}

impl TlsConfig {
    /// Whether the gRPC port serves TLS.
    pub fn enabled(&self) -> bool {
        !self.cert_path.is_empty()
    }

    /// Checks that the keys fit together and that a non-loopback `listen` is protected.
    pub fn check(&self, listen: SocketAddr) -> Result<(), String> {
        if self.cert_path.is_empty() != self.key_path.is_empty() {
            return Err("tls.cert_path and tls.key_path go together: set both (PEM files) or neither".into());
        }
        if !self.enabled() && !self.client_ca_path.is_empty() {
            return Err("tls.client_ca_path needs TLS: set tls.cert_path and tls.key_path too".into());
        }
        if self.client_ca_path.is_empty() && !self.client_tenants.is_empty() {
            return Err("tls.client_tenants needs client certificates: set tls.client_ca_path to the CA that \
                        signs them"
                .into());
        }
        if let Some((subject, _)) = self.client_tenants.iter().find(|(s, t)| s.is_empty() || t.is_empty()) {
            return Err(format!("tls.client_tenants: {subject:?} maps to an empty tenant or is empty itself"));
        }
        if !self.enabled() && !listen.ip().is_loopback() && !self.allow_plaintext_non_loopback {
            return Err(format!(
                "listen = \"{listen}\" is reachable from other machines but TLS is off, so frames, poses and \
                 tokens would cross the network in plain text: set tls.cert_path and tls.key_path \
                 (SCOUT_TLS_CERT_PATH, SCOUT_TLS_KEY_PATH), listen on 127.0.0.1, or set \
                 tls.allow_plaintext_non_loopback = true when a TLS-terminating proxy or a trusted network \
                 protects the port"
            ));
        }
        Ok(())
    }
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".into(),
            metrics_listen: "127.0.0.1:9464".into(),
            pod_name: String::new(),
            sessions: SessionsConfig::default(),
            scheduler: SchedulerConfig::default(),
            pipeline: PipelineSection::default(),
            tracker: TrackerConfig::default(),
            odometry: OdometrySection::default(),
            uncertainty: UncertaintyConfig::default(),
            models: ModelsConfig::default(),
            mapping: MappingConfig::default(),
            auth: AuthConfig::default(),
            quotas: QuotasConfig::default(),
            shutdown: ShutdownConfig::default(),
            checkpoints: CheckpointsConfig::default(),
            web: WebConfig::default(),
            tls: TlsConfig::default(),
        }
    }
}

impl Default for SessionsConfig {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            idle_timeout_s: 600,
            frame_queue: 8,
            backpressure: BackpressurePolicy::Block,
            max_message_bytes: 16 * 1024 * 1024,
            keepalive_interval_s: 20,
            keepalive_timeout_s: 10,
        }
    }
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2);
        Self { max_concurrent: cores.max(1), quantum_ms: 20.0, device_memory_budget_mb: 0 }
    }
}

impl Default for TrackerConfig {
    fn default() -> Self {
        let bundle = scout_slam::track::bundle::BundleConfig::default();
        Self {
            keyframe_flow_px: bundle.keyframe_flow_px,
            max_frames_between_keyframes: bundle.max_frames_between_keyframes as u32,
            window: bundle.window as u32,
            motion_iterations: bundle.motion_iterations,
            pyramid_levels: bundle.pyramid_levels as u32,
            max_depth_m: f64::from(bundle.max_depth_m),
            photometric_refinement: bundle.photometric_refinement.is_some(),
        }
    }
}

impl Default for OdometrySection {
    fn default() -> Self {
        let odometry = scout_slam::track::OdometryConfig::default();
        Self {
            keyframe_flow_px: odometry.keyframe_flow_px,
            max_depth_m: odometry.max_depth_m,
            pyramid_levels: odometry.pyramid_levels,
            iterations_per_level: odometry.iterations_per_level,
        }
    }
}

impl Default for AuthConfig {
    fn default() -> Self {
        Self { enabled: false, default_tenant: "default".into(), tenants_file: String::new(), tokens: BTreeMap::new() }
    }
}

impl Default for ShutdownConfig {
    fn default() -> Self {
        Self { grace_s: 10 }
    }
}

impl Config {
    /// Defaults for a server embedded in another program (the demo, benchmarks): an ephemeral
    /// port on 127.0.0.1, no metrics endpoint, and no frame-rate quota (one user, and a benchmark
    /// streams as fast as the engine tracks).
    pub fn in_process() -> Self {
        let quotas = QuotasConfig { max_fps: QuotasConfig::MAX_FPS, ..QuotasConfig::default() };
        Self { listen: "127.0.0.1:0".into(), metrics_listen: String::new(), quotas, ..Self::default() }
    }

    /// Loads the configuration: defaults, then `file` (if any), then `SCOUT_*` variables from
    /// `env`, then `overrides` (`key=value` pairs, as given to `--set`).
    pub fn load(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        overrides: &[(String, String)],
    ) -> Result<Self, ConfigError> {
        let text = match file {
            Some(path) => Some(
                std::fs::read_to_string(path)
                    .map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?,
            ),
            None => None,
        };
        let origin = file.map(|path| path.display().to_string()).unwrap_or_default();
        Self::load_text(text.as_deref().map(|text| (text, origin.as_str())), env, overrides)
    }

    /// The configuration of a file's `text` alone (defaults, then the file), checked as
    /// [`Self::load`] checks it; `origin` names the file in errors.
    pub fn from_toml_text(text: &str, origin: &str) -> Result<Self, ConfigError> {
        Self::load_text(Some((text, origin)), std::iter::empty(), &[])
    }

    /// [`Self::load`] after the file is read: `file` is its text and its name.
    pub(crate) fn load_text(
        file: Option<(&str, &str)>,
        env: impl IntoIterator<Item = (String, String)>,
        overrides: &[(String, String)],
    ) -> Result<Self, ConfigError> {
        let mut value = toml::Value::try_from(Config::default()).map_err(|e| ConfigError::Invalid(e.to_string()))?;
        if let Some((text, origin)) = file {
            let from_file: toml::Value =
                toml::from_str(text).map_err(|e| ConfigError::Invalid(format!("{origin}: {e}")))?;
            merge(&mut value, from_file);
        }
        let keys = leaf_keys(&value);
        let by_env_name: BTreeMap<String, String> =
            keys.iter().map(|k| (format!("SCOUT_{}", k.replace('.', "_").to_uppercase()), k.clone())).collect();
        for (name, raw) in env {
            if let Some(key) = by_env_name.get(&name) {
                set_key(&mut value, key, &raw)?;
            }
        }
        for (key, raw) in overrides {
            if key.starts_with("auth.tokens.") {
                set_key(&mut value, key, raw)?;
            } else if !keys.contains(key) {
                return Err(ConfigError::UnknownKey(key.clone()));
            } else {
                set_key(&mut value, key, raw)?;
            }
        }
        let config: Config = value.try_into().map_err(|e: toml::de::Error| ConfigError::Invalid(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Checks values that the schema cannot express.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.tls.check(self.listen_addr()?).map_err(ConfigError::Invalid)?;
        if !self.metrics_listen.is_empty() {
            parse_addr("metrics_listen", &self.metrics_listen)?;
        }
        let positive = [
            ("sessions.max_sessions", self.sessions.max_sessions),
            ("sessions.frame_queue", self.sessions.frame_queue),
            ("scheduler.max_concurrent", self.scheduler.max_concurrent),
            ("sessions.max_message_bytes", self.sessions.max_message_bytes),
            ("sessions.keepalive_interval_s", self.sessions.keepalive_interval_s as usize),
            ("sessions.keepalive_timeout_s", self.sessions.keepalive_timeout_s as usize),
            ("mapping.inbox", self.mapping.inbox),
            ("checkpoints.every_keyframes", self.checkpoints.every_keyframes),
        ];
        for (key, value) in positive {
            if value == 0 {
                return Err(ConfigError::Invalid(format!("{key} must be at least 1")));
            }
        }
        if !self.pod_name.is_empty() && !is_pod_name(&self.pod_name) {
            return Err(ConfigError::Invalid(format!(
                "pod_name = {:?}: use 1 to {POD_NAME_MAX} ASCII letters, digits, `.`, `_` or `-` (it is sent as a header)",
                self.pod_name
            )));
        }
        if self.checkpoints.shared && self.checkpoints.dir.is_empty() {
            return Err(ConfigError::Invalid(
                "checkpoints.shared = true needs checkpoints.dir: the directory on the volume the servers share".into(),
            ));
        }
        if !(self.scheduler.quantum_ms.is_finite() && self.scheduler.quantum_ms > 0.0) {
            return Err(ConfigError::Invalid("scheduler.quantum_ms must be positive".into()));
        }
        self.tracker.check().map_err(ConfigError::Invalid)?;
        self.odometry.check().map_err(ConfigError::Invalid)?;
        self.quotas.check("quotas").map_err(ConfigError::Invalid)?;
        if !self.auth.tenants_file.is_empty() && !self.auth.tokens.is_empty() {
            return Err(ConfigError::Invalid(
                "auth.tenants_file and auth.tokens are both set: keep one list of tenants. Move each plain token's \
                 tenant to the file (`scout-server tenant add NAME --tenants-file FILE` makes a new token) and \
                 remove [auth.tokens]"
                    .into(),
            ));
        }
        if self.auth.enabled && self.auth.tokens.is_empty() && self.auth.tenants_file.is_empty() {
            return Err(ConfigError::Invalid(
                "auth.enabled is true but no tenant can call: set auth.tenants_file (make it with \
                 `scout-server tenant add NAME --tenants-file FILE`)"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The parsed gRPC listen address.
    pub fn listen_addr(&self) -> Result<SocketAddr, ConfigError> {
        parse_addr("listen", &self.listen)
    }

    /// The parsed metrics address, `None` when disabled.
    pub fn metrics_addr(&self) -> Result<Option<SocketAddr>, ConfigError> {
        if self.metrics_listen.is_empty() {
            Ok(None)
        } else {
            parse_addr("metrics_listen", &self.metrics_listen).map(Some)
        }
    }

    /// This server's pod name: `pod_name`, else the host name (Kubernetes sets it to the pod's
    /// name), else `scout-server`.
    pub fn pod_name(&self) -> String {
        if !self.pod_name.is_empty() {
            return self.pod_name.clone();
        }
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .or_else(|| std::env::var("HOSTNAME").ok())
            .map(|name| name.trim().to_string())
            .unwrap_or_default();
        if is_pod_name(&host) { host } else { "scout-server".to_string() }
    }

    /// The configuration as TOML, every key spelled out.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot render config: {e}"))
    }
}

/// Longest `pod_name` (a DNS name's limit; Kubernetes pod names are shorter).
const POD_NAME_MAX: usize = 253;

/// Whether `name` can be a pod name: it goes into a header and a file, so plain ASCII only.
fn is_pod_name(name: &str) -> bool {
    (1..=POD_NAME_MAX).contains(&name.len())
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
}

fn parse_addr(key: &str, text: &str) -> Result<SocketAddr, ConfigError> {
    text.parse()
        .map_err(|e| ConfigError::Invalid(format!("{key} = {text:?} is not an address like 127.0.0.1:50051: {e}")))
}

fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(base), toml::Value::Table(over)) => {
            for (key, value) in over {
                match base.get_mut(&key) {
                    Some(slot) if slot.is_table() && value.is_table() => merge(slot, value),
                    _ => {
                        base.insert(key, value);
                    }
                }
            }
        }
        (base, over) => *base = over,
    }
}

fn leaf_keys(value: &toml::Value) -> Vec<String> {
    fn walk(prefix: &str, value: &toml::Value, out: &mut Vec<String>) {
        match value {
            toml::Value::Table(table) if prefix != "auth.tokens" => {
                for (key, child) in table {
                    let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                    walk(&path, child, out);
                }
            }
            _ => out.push(prefix.to_string()),
        }
    }
    let mut out = Vec::new();
    walk("", value, &mut out);
    out
}

fn set_key(value: &mut toml::Value, key: &str, raw: &str) -> Result<(), ConfigError> {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().ok_or_else(|| ConfigError::UnknownKey(key.into()))?;
    let mut node = value;
    for part in parts {
        let table = node.as_table_mut().ok_or_else(|| ConfigError::UnknownKey(key.into()))?;
        node = table.entry(part).or_insert_with(|| toml::Value::Table(Default::default()));
    }
    let table = node.as_table_mut().ok_or_else(|| ConfigError::UnknownKey(key.into()))?;
    // A value that parses as a TOML scalar keeps its type (numbers, booleans); anything else is a string.
    let parsed = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let parsed = match (table.get(last), parsed) {
        (Some(toml::Value::String(_)), other) if !other.is_str() => toml::Value::String(raw.to_string()),
        (Some(toml::Value::Float(_)), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
        (_, other) => other,
    };
    table.insert(last.to_string(), parsed);
    Ok(())
}

impl TrackerConfig {
    /// Checks the settings against their ranges (the text names the key).
    pub fn check(&self) -> Result<(), String> {
        let t = self;
        in_range("tracker.keyframe_flow_px", t.keyframe_flow_px, 0.5, 32.0)?;
        in_range("tracker.max_frames_between_keyframes", f64::from(t.max_frames_between_keyframes), 1.0, 300.0)?;
        in_range("tracker.window", f64::from(t.window), 3.0, 100.0)?;
        in_range("tracker.motion_iterations", f64::from(t.motion_iterations), 1.0, 50.0)?;
        in_range("tracker.pyramid_levels", f64::from(t.pyramid_levels), 1.0, 5.0)?;
        in_range("tracker.max_depth_m", t.max_depth_m, 0.5, 100.0)
    }
}

impl OdometrySection {
    /// Checks the settings against their ranges (the text names the key).
    pub fn check(&self) -> Result<(), String> {
        let o = self;
        in_range("odometry.keyframe_flow_px", o.keyframe_flow_px, 1.0, 500.0)?;
        in_range("odometry.max_depth_m", o.max_depth_m, 0.5, 100.0)?;
        in_range("odometry.pyramid_levels", f64::from(o.pyramid_levels), 1.0, 6.0)?;
        in_range("odometry.iterations_per_level", f64::from(o.iterations_per_level), 1.0, 100.0)
    }
}

fn in_range(key: &str, value: f64, low: f64, high: f64) -> Result<(), String> {
    if value.is_finite() && (low..=high).contains(&value) {
        Ok(())
    } else {
        Err(format!("{key} = {value} is outside its range [{low}, {high}]"))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        Config::default().validate().unwrap();
    }

    #[test]
    fn file_then_env_then_flags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scout.toml");
        std::fs::write(&path, "listen = \"127.0.0.1:6000\"\n[sessions]\nframe_queue = 3\nidle_timeout_s = 5\n")
            .unwrap();
        let env = vec![
            ("SCOUT_SESSIONS_FRAME_QUEUE".to_string(), "4".to_string()),
            ("SCOUT_SESSIONS_BACKPRESSURE".to_string(), "reject".to_string()),
            ("UNRELATED".to_string(), "x".to_string()),
        ];
        let flags = vec![("sessions.idle_timeout_s".to_string(), "9".to_string())];
        let config = Config::load(Some(&path), env, &flags).unwrap();
        assert_eq!(config.listen, "127.0.0.1:6000");
        assert_eq!(config.sessions.frame_queue, 4);
        assert_eq!(config.sessions.backpressure, BackpressurePolicy::Reject);
        assert_eq!(config.sessions.idle_timeout_s, 9);
        let env = vec![
            ("SCOUT_CHECKPOINTS_DIR".to_string(), "/var/lib/scout".to_string()),
            ("SCOUT_CHECKPOINTS_EVERY_KEYFRAMES".to_string(), "5".to_string()),
            ("SCOUT_CHECKPOINTS_FSYNC".to_string(), "frame".to_string()),
        ];
        let config = Config::load(None, env, &[]).unwrap();
        assert_eq!((config.checkpoints.dir.as_str(), config.checkpoints.every_keyframes), ("/var/lib/scout", 5));
        assert_eq!(config.checkpoints.fsync, FsyncPolicy::Frame);
        let bad = vec![("checkpoints.fsync".to_string(), "always".to_string())];
        assert!(Config::load(None, Vec::new(), &bad).is_err());
    }

    #[test]
    fn the_pod_name_comes_from_scout_pod_name_or_the_host() {
        let env = vec![("SCOUT_POD_NAME".to_string(), "scout-7".to_string())];
        assert_eq!(Config::load(None, env, &[]).unwrap().pod_name(), "scout-7");
        let host = Config::default().pod_name();
        assert!(is_pod_name(&host), "{host:?}");
        let bad = Config::load(None, Vec::new(), &[("pod_name".into(), "a b".into())]).unwrap_err().to_string();
        assert!(bad.contains("pod_name"), "{bad}");
        let shared = vec![("checkpoints.shared".to_string(), "true".to_string())];
        let error = Config::load(None, Vec::new(), &shared).unwrap_err().to_string();
        assert!(error.contains("checkpoints.dir"), "{error}");
    }

    #[test]
    fn float_keys_accept_integers_and_tokens_accept_new_keys() {
        let flags = vec![
            ("tracker.keyframe_flow_px".to_string(), "4".to_string()),
            ("auth.enabled".to_string(), "true".to_string()),
            ("auth.tokens.s3cret".to_string(), "tenant-a".to_string()),
        ];
        let config = Config::load(None, Vec::new(), &flags).unwrap();
        assert_eq!(config.tracker.keyframe_flow_px, 4.0);
        assert_eq!(config.auth.tokens.get("s3cret").map(String::as_str), Some("tenant-a"));
    }

    #[test]
    fn the_mapping_rasteriser_is_chosen_by_name() {
        for (name, choice) in [
            ("auto", RasterizerChoice::Auto),
            ("gpu", RasterizerChoice::Gpu),
            ("cpu", RasterizerChoice::Cpu),
            ("reference", RasterizerChoice::Reference),
        ] {
            let config = Config::load(None, Vec::new(), &[("mapping.rasterizer".into(), name.into())]).unwrap();
            assert_eq!(config.mapping.rasterizer, choice, "{name}");
        }
        assert!(Config::load(None, Vec::new(), &[("mapping.rasterizer".into(), "tpu".into())]).is_err());
    }

    #[test]
    fn unknown_keys_and_bad_values_are_reported() {
        let err = Config::load(None, Vec::new(), &[("sessions.nope".into(), "1".into())]).unwrap_err();
        assert!(matches!(err, ConfigError::UnknownKey(_)));
        let err = Config::load(None, Vec::new(), &[("sessions.frame_queue".into(), "0".into())]).unwrap_err();
        assert!(err.to_string().contains("frame_queue"));
        let err = Config::load(None, Vec::new(), &[("listen".into(), "nowhere".into())]).unwrap_err();
        assert!(err.to_string().contains("listen"));
    }

    #[test]
    fn tenants_file_and_quotas_are_checked() {
        let set = |pairs: &[(&str, &str)]| {
            let flags: Vec<(String, String)> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
            Config::load(None, Vec::new(), &flags)
        };
        let both = set(&[("auth.tenants_file", "/etc/scout/tenants.toml"), ("auth.tokens.s3cret", "acme")]);
        assert!(both.unwrap_err().to_string().contains("both set"));
        let config = set(&[("auth.enabled", "true"), ("auth.tenants_file", "/etc/scout/tenants.toml")]).unwrap();
        assert_eq!(config.auth.tenants_file, "/etc/scout/tenants.toml");
        let nobody = set(&[("auth.enabled", "true")]).unwrap_err().to_string();
        assert!(nobody.contains("auth.tenants_file"), "{nobody}");
        let env = vec![("SCOUT_QUOTAS_MAX_SESSIONS".to_string(), "3".to_string())];
        assert_eq!(Config::load(None, env, &[]).unwrap().quotas.max_sessions, 3);
        let zero_fps = set(&[("quotas.max_fps", "0")]).unwrap_err().to_string();
        assert!(zero_fps.contains("quotas.max_fps") && zero_fps.contains("[1, 10000]"), "{zero_fps}");
    }

    #[test]
    fn plaintext_is_refused_off_loopback_unless_allowed() {
        let listen = |addr: &str| vec![("listen".to_string(), addr.to_string())];
        for loopback in ["127.0.0.1:50051", "[::1]:50051", "127.0.0.2:0"] {
            Config::load(None, Vec::new(), &listen(loopback)).unwrap();
        }
        for open in ["0.0.0.0:50051", "[::]:50051", "10.0.0.5:50051"] {
            let err = Config::load(None, Vec::new(), &listen(open)).unwrap_err().to_string();
            assert!(err.contains("tls.cert_path") && err.contains("allow_plaintext_non_loopback"), "{err}");
        }
        let mut allowed = listen("0.0.0.0:50051");
        allowed.push(("tls.allow_plaintext_non_loopback".into(), "true".into()));
        Config::load(None, Vec::new(), &allowed).unwrap();
        let env = vec![
            ("SCOUT_LISTEN".to_string(), "0.0.0.0:50051".to_string()),
            ("SCOUT_TLS_CERT_PATH".to_string(), "/etc/scout/server.pem".to_string()),
            ("SCOUT_TLS_KEY_PATH".to_string(), "/etc/scout/server.key".to_string()),
        ];
        let config = Config::load(None, env, &[]).unwrap();
        assert!(config.tls.enabled());
        assert_eq!(config.tls.key_path, "/etc/scout/server.key");
    }

    #[test]
    fn tls_keys_must_fit_together() {
        let load = |pairs: &[(&str, &str)]| {
            let pairs: Vec<(String, String)> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
            Config::load(None, Vec::new(), &pairs).map_err(|e| e.to_string())
        };
        assert!(load(&[("tls.cert_path", "a.pem")]).unwrap_err().contains("tls.key_path"));
        assert!(load(&[("tls.key_path", "a.key")]).unwrap_err().contains("tls.cert_path"));
        assert!(load(&[("tls.client_ca_path", "ca.pem")]).unwrap_err().contains("needs TLS"));
        let tls = [("tls.cert_path", "a.pem"), ("tls.key_path", "a.key"), ("tls.client_ca_path", "ca.pem")];
        assert!(load(&tls).is_ok());

        let mut config = Config::default();
        config.tls.client_tenants.insert("robot-7".into(), "acme".into());
        let err = config.validate().unwrap_err().to_string();
        assert!(err.contains("tls.client_ca_path"), "{err}");
        config.tls.cert_path = "a.pem".into();
        config.tls.key_path = "a.key".into();
        config.tls.client_ca_path = "ca.pem".into();
        config.validate().unwrap();
        config.tls.client_tenants.insert("robot-8".into(), String::new());
        assert!(config.validate().unwrap_err().to_string().contains("robot-8"));
    }

    #[test]
    fn printed_config_parses_back() {
        let text = Config::default().to_toml();
        let back: Config = toml::from_str(&text).unwrap();
        assert_eq!(back, Config::default());
    }

    #[test]
    fn the_documented_deploy_config_is_the_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/scout.toml");
        let loaded = Config::load(Some(&path), Vec::new(), &[]).unwrap();
        // max_concurrent defaults to the core count; every other scheduler key must match.
        let scheduler =
            SchedulerConfig { max_concurrent: loaded.scheduler.max_concurrent, ..SchedulerConfig::default() };
        let expected = Config { scheduler, ..Config::default() };
        assert_eq!(loaded, expected, "deploy/scout.toml drifted from Config::default()");
    }
}
