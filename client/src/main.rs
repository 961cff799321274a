//! `scout`: stream datasets to a Scout server, run the engine offline, evaluate trajectories.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use scout_client::connect::{TlsOptions, connect_with, for_session};
use scout_client::demo::{DemoOptions, run_demo};
use scout_client::offline::{run_offline_then, stage_breakdown};
use scout_client::renders::{create_render_dir, finish_and_render, render_file_name, write_render};
use scout_client::report::{format_ate, frame_progress, seconds_progress};
use scout_client::source::{CameraChoice, FrameSource, SynthSource, TumSource};
use scout_client::stream::{
    SessionOptions, StreamOptions, close_session, fetch_trajectory, open_session, stream_session,
};
use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::io::{read_trajectory, write_trajectory};
use scout_slam::pipeline::Pipeline;

/// Scout command-line client.
///
/// Start here:
///   scout demo                                   # everything in-process, prints ATE
///   scout-server &                               # then, in another shell:
///   scout stream --tum data/rgbd_dataset_freiburg1_desk --out est.txt
///   scout eval --gt data/rgbd_dataset_freiburg1_desk/groundtruth.txt --est est.txt
///   scout sessions --server https://scout.example:50051 --tls-ca ca.pem   # a TLS server
///   scout health                                 # exit 0 when the server answers SERVING
#[derive(Debug, Parser)]
#[command(name = "scout", version, verbatim_doc_comment)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the whole system on a generated dynamic scene: in-process server, gRPC stream, ATE.
    Demo(DemoArgs),
    /// Stream a TUM/Bonn dataset to a server and write the estimated trajectory (TUM format).
    Stream(StreamArgs),
    /// Run the engine directly on a dataset, without a server, and write the trajectory.
    Run(RunArgs),
    /// Absolute trajectory error of an estimate against ground truth (agrees with evo_ape).
    Eval(EvalArgs),
    /// List the sessions open on a server.
    Sessions(SessionsArgs),
    /// Render a session's map from any pose (the server must run with mapping.enabled = true).
    Render(RenderArgs),
    /// Write a generated scene to disk in TUM layout (ground truth, masks, static views); `--list` shows the presets.
    Synth(SynthArgs),
    /// Score keyframe renders (`run --render-dir`) against a generated sequence's static views: PSNR / SSIM off the movers, PSNR on them.
    Score(ScoreArgs),
    /// Load-test a server: N concurrent sessions streaming at F frames/s; pose latency percentiles, throughput, errors, server memory.
    Loadtest(LoadtestArgs),
    /// Ask a server's grpc.health.v1 service; exit 0 only when it answers SERVING (for health checks and probes).
    Health(HealthArgs),
}

#[derive(Debug, Args)]
#[command(after_help = "Examples:
  scout health                                          # http://127.0.0.1:50051, scout.v1.ScoutService
  scout health --server https://scout.example:50051 --tls-ca ca.pem --timeout 3
  scout health --service \"\"                             # the whole server instead of the Scout service

Prints the status (SERVING, NOT_SERVING, ...) on stdout and exits 0 only for SERVING; any other
answer, no answer within --timeout, a refused connection or a TLS failure exits 1 (what Docker's
HEALTHCHECK and Kubernetes exec probes read; the reason goes to stderr). The Scout service turns
NOT_SERVING when a shutdown begins, while \"\" stays SERVING until the process ends, so probes
should ask for the Scout service (the default). Health needs no token: --token is not taken.")]
struct HealthArgs {
    /// Server URL; `https://` connects over TLS.
    #[arg(long, default_value = "http://127.0.0.1:50051", env = "SCOUT_SERVER")]
    server: String,
    #[command(flatten)]
    tls: TlsArgs,
    /// The service to ask about; "" is the whole server.
    #[arg(long, default_value = scout_client::health::SCOUT_SERVICE)]
    service: String,
    /// Seconds to wait for the answer, connecting included (fractions allowed: 0.5).
    #[arg(long, default_value_t = 5.0, value_parser = parse_timeout)]
    timeout: f64,
}

fn parse_timeout(text: &str) -> Result<f64, String> {
    let seconds: f64 = text.trim().parse().map_err(|_| format!("expected seconds, e.g. 3 or 0.5, got {text:?}"))?;
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 3600.0) {
        return Err(format!("the timeout must be more than 0 and at most 3600 seconds, got {text}"));
    }
    Ok(seconds)
}

#[derive(Debug, Args)]
#[command(after_help = "Examples:
  scout loadtest --sessions 8 --fps 5 --duration 60 --profile fast
  scout loadtest --sessions 32 --fps 1 --duration 600 --synth static_xyz --json > soak.json
  scout loadtest --server http://10.0.0.5:50051 --metrics http://10.0.0.5:9464/metrics --tum walk
  scout loadtest --server http://10.0.0.5:50051 --server http://10.0.0.6:50051 \
    --metrics http://10.0.0.5:9464/metrics --metrics http://10.0.0.6:9464/metrics

Each session streams the same frames (played forwards and backwards, so the camera never jumps)
at most F per second; a server that pushes back shows as fewer frames/s than asked. Refused
sessions and failed streams are counted by gRPC status code. With several --server, session i
goes to the i-th server round-robin.")]
struct LoadtestArgs {
    /// Server URL; repeat it (or separate URLs by commas) to spread the sessions round-robin
    /// over several servers, e.g. the pods behind a Service without a proxy.
    #[arg(
        long = "server",
        value_name = "URL",
        default_value = "http://127.0.0.1:50051",
        env = "SCOUT_SERVER",
        value_delimiter = ','
    )]
    servers: Vec<String>,
    #[command(flatten)]
    access: AccessArgs,
    /// Concurrent sessions.
    #[arg(long, default_value_t = 4)]
    sessions: usize,
    /// Frames per second each session sends (at most).
    #[arg(long, default_value_t = 5.0)]
    fps: f64,
    /// How long to stream, seconds.
    #[arg(long, default_value_t = 30)]
    duration: u64,
    /// Stream this dataset folder (TUM layout) ...
    #[arg(long, conflicts_with = "synth")]
    tum: Option<PathBuf>,
    /// ... or a generated scene (`scout synth --list` shows the presets).
    #[arg(long, default_value = "static_xyz")]
    synth: String,
    /// Frames of the generated scene (its size is the preset's).
    #[arg(long, default_value_t = 60)]
    frames: usize,
    #[command(flatten)]
    camera: CameraArgs,
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// The server's Prometheus endpoint, sampled every second for its memory and queue depths;
    /// repeat it for several servers (their figures are summed); "" samples none.
    #[arg(long, default_value = "http://127.0.0.1:9464/metrics")]
    metrics: Vec<String>,
    /// Print the report as one JSON object.
    #[arg(long)]
    json: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Args)]
#[command(after_help = "Example:
  scout synth --preset dynamic_walk --frames 200 --width 640 --height 480 --out walk
  scout run --tum walk --out est.txt --render-dir renders
  scout score --renders renders --tum walk

With --tum the references are SEQ/static/rgb, the masks SEQ/masks and the inputs SEQ/rgb
(what `scout synth` writes); on the movers the input frames' own score is printed too: a map
without ghosts beats that copy of the input. For other data name them: --reference DIR (e.g. a real sequence's rgb/, then the
movers count as errors) and optionally --masks DIR (8-bit PNGs, non-zero on movers).")]
struct ScoreArgs {
    /// Folder of renders (PNG, named like the keyframes' colour files).
    #[arg(long)]
    renders: PathBuf,
    /// A generated sequence (`scout synth --out`): references from static/rgb, masks from masks.
    #[arg(long, required_unless_present = "reference")]
    tum: Option<PathBuf>,
    /// Folder of reference images (overrides the sequence's static/rgb).
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Folder of mover masks (overrides the sequence's masks).
    #[arg(long)]
    masks: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct DemoArgs {
    /// Generated scene: static_xyz, static_halfsphere, static_rpy, dynamic_walk, dynamic_crowd, dynamic_static_cam.
    #[arg(long, default_value = "dynamic_walk")]
    preset: String,
    /// Number of frames (default: the preset's).
    #[arg(long)]
    frames: Option<usize>,
    /// Where to write trajectory.txt and groundtruth.txt.
    #[arg(long, default_value = "scout-demo")]
    out_dir: PathBuf,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Where a dataset's intrinsics come from.
#[derive(Debug, Args)]
struct CameraArgs {
    /// Named intrinsics preset: tum-fr1, tum-fr2, tum-fr3, bonn (default: calib.txt in the dataset folder).
    #[arg(long)]
    camera: Option<String>,
    /// Focal length x in pixels (with --fy --cx --cy, overrides calib.txt and --camera).
    #[arg(long, requires_all = ["fy", "cx", "cy"])]
    fx: Option<f64>,
    /// Focal length y in pixels.
    #[arg(long)]
    fy: Option<f64>,
    /// Principal point x in pixels.
    #[arg(long)]
    cx: Option<f64>,
    /// Principal point y in pixels.
    #[arg(long)]
    cy: Option<f64>,
    /// Raw depth units per metre.
    #[arg(long, default_value_t = 5000.0)]
    depth_scale: f64,
}

/// What the session runs, shared by `stream` and `run`. With none of these, both run what a
/// default server session runs: SCOUT-SLAM (bundle adjustment with dual uncertainty; mapping
/// where a real GPU is found).
#[derive(Debug, Args)]
struct PipelineArgs {
    /// Monocular: ignore depth; the trajectory has arbitrary scale (evaluated with Sim(3)).
    #[arg(long)]
    mono: bool,
    /// `scout` (SCOUT-SLAM, the default) or `fast` (dense RGB-D odometry: quicker, no
    /// uncertainty, not SCOUT-SLAM). Same as `--set pipeline.profile=...`.
    #[arg(long, value_name = "PROFILE")]
    profile: Option<String>,
    /// A configuration key (repeatable), as in the server's config file, e.g.
    /// `--set uncertainty.enabled=false` (uniform BA weights), `--set tracker.window=15`,
    /// `--set mapping.enabled=true`. `run` takes every key of the server's config; `stream`
    /// the per-session ones (pipeline.*, uncertainty.*, mapping.enabled, mapping.preset,
    /// tracker.*, odometry.*), sent with CreateSession.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_key_value)]
    set: Vec<(String, String)>,
    /// A TOML file in the server's format (`deploy/scout.toml` documents every key). `run` uses
    /// it whole (then `SCOUT_*` environment variables, then `--set`); `stream` sends its
    /// per-session keys.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

fn parse_key_value(text: &str) -> Result<(String, String), String> {
    let (key, value) = text.split_once('=').ok_or_else(|| format!("expected KEY=VALUE, got {text:?}"))?;
    Ok((key.trim().to_string(), value.trim().to_string()))
}

impl PipelineArgs {
    fn alignment(&self) -> Alignment {
        if self.mono { Alignment::Sim3 } else { Alignment::Se3 }
    }

    /// `--set` pairs with `--profile` first (a later `--set pipeline.profile` wins).
    fn overrides(&self) -> Vec<(String, String)> {
        let profile = self.profile.iter().map(|p| ("pipeline.profile".to_string(), p.clone()));
        profile.chain(self.set.iter().cloned()).collect()
    }

    /// The whole server configuration `run` resolves its pipeline against.
    fn server_config(&self) -> anyhow::Result<scout_server::Config> {
        Ok(scout_server::Config::load(self.config.as_deref(), std::env::vars(), &self.overrides())?)
    }

    /// The per-session options `stream` sends: the file's session keys, then `--profile` and
    /// `--set`.
    fn session_options(&self) -> anyhow::Result<SessionOptions> {
        let mut options = scout_server::options::SessionOptions::default();
        if let Some(path) = &self.config {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            let table: toml::Table =
                toml::from_str(&text).with_context(|| format!("{} is not TOML", path.display()))?;
            let mut ignored = Vec::new();
            for (key, value) in flatten_toml(&table) {
                if scout_server::options::SESSION_KEYS.contains(&key.as_str()) {
                    // "auto" is the server's own default: the session leaves it to the server.
                    if !(key == "mapping.enabled" && value == "auto") {
                        options.set(&key, &value)?;
                    }
                } else {
                    ignored.push(key);
                }
            }
            if !ignored.is_empty() {
                println!("{}: not per-session, left to the server: {}", path.display(), ignored.join(", "));
            }
        }
        for (key, value) in self.overrides() {
            options.set(&key, &value)?;
        }
        Ok(SessionOptions { monocular: self.mono, pipeline: options })
    }
}

/// `a.b = v` leaves of a TOML table as (`"a.b"`, `"v"`).
fn flatten_toml(table: &toml::Table) -> Vec<(String, String)> {
    fn walk(prefix: &str, value: &toml::Value, out: &mut Vec<(String, String)>) {
        match value {
            toml::Value::Table(table) => {
                for (key, child) in table {
                    let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                    walk(&path, child, out);
                }
            }
            toml::Value::String(text) => out.push((prefix.to_string(), text.clone())),
            other => out.push((prefix.to_string(), other.to_string())),
        }
    }
    let mut out = Vec::new();
    for (key, value) in table {
        walk(key, value, &mut out);
    }
    out
}

impl CameraArgs {
    fn choice(&self) -> CameraChoice {
        let intrinsics = match (self.fx, self.fy, self.cx, self.cy) {
            (Some(fx), Some(fy), Some(cx), Some(cy)) => Some([fx, fy, cx, cy]),
            _ => None,
        };
        CameraChoice { preset: self.camera.clone(), intrinsics, ignore_distortion: false }
    }
}

/// Where the server is and how to authenticate.
#[derive(Debug, Args)]
struct ServerArgs {
    /// Server URL; `https://` connects over TLS.
    #[arg(long, default_value = "http://127.0.0.1:50051", env = "SCOUT_SERVER")]
    server: String,
    #[command(flatten)]
    access: AccessArgs,
}

/// How to authenticate and encrypt, whichever server.
#[derive(Debug, Args)]
struct AccessArgs {
    /// Bearer token when the server has auth enabled.
    #[arg(long, env = "SCOUT_TOKEN")]
    token: Option<String>,
    #[command(flatten)]
    tls: TlsArgs,
}

/// How to reach an `https://` server.
#[derive(Debug, Args)]
struct TlsArgs {
    /// CA certificate (PEM) to trust for an https:// server instead of the system's roots.
    #[arg(long, env = "SCOUT_TLS_CA", value_name = "PATH")]
    tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for a server that requires one (mTLS); needs --tls-key.
    #[arg(long, env = "SCOUT_TLS_CERT", value_name = "PATH", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The client certificate's private key (PEM).
    #[arg(long, env = "SCOUT_TLS_KEY", value_name = "PATH", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// The name the server's certificate must carry, when it is not the URL's host.
    #[arg(long, env = "SCOUT_TLS_DOMAIN", value_name = "NAME")]
    tls_domain: Option<String>,
}

impl TlsArgs {
    fn options(&self) -> TlsOptions {
        TlsOptions {
            ca: self.tls_ca.clone(),
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
            domain: self.tls_domain.clone(),
        }
    }
}

impl AccessArgs {
    fn tls(&self) -> TlsOptions {
        self.tls.options()
    }
}

impl ServerArgs {
    async fn connect(&self) -> anyhow::Result<scout_client::connect::ScoutClient> {
        connect_with(&self.server, self.access.token.as_deref(), &self.access.tls()).await
    }
}

#[derive(Debug, Args)]
struct StreamArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Dataset folder in TUM layout (rgb.txt, depth.txt or associations.txt).
    #[arg(long)]
    tum: PathBuf,
    /// Trajectory output (TUM format); with --sessions N > 1, session i writes FILE with `.i` before the extension.
    #[arg(long)]
    out: PathBuf,
    /// Stream the dataset in N concurrent sessions (a load test).
    #[arg(long, default_value_t = 1)]
    sessions: usize,
    /// Pace frames at their recorded timestamps instead of as fast as the server takes them.
    #[arg(long)]
    realtime: bool,
    #[command(flatten)]
    camera: CameraArgs,
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// After streaming, run the server's final optimisation (FinishSession) and write one render
    /// per keyframe at its refined pose and the input size into this folder, named exactly like
    /// the keyframe's colour file (for evaluation against the inputs); then close the session.
    /// The session asks to map (the server must allow it: mapping.enabled not false). Needs a
    /// single session (--sessions 1).
    #[arg(long)]
    render_dir: Option<PathBuf>,
    /// Leave the session open after the last frame, to look at it in the web page or render it
    /// later; the trajectory written is the one so far (no final optimisation). The server
    /// closes the session after `sessions.idle_timeout_s` without requests.
    #[arg(long, conflicts_with = "render_dir")]
    keep_open: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Args)]
struct RunArgs {
    /// Dataset folder in TUM layout.
    #[arg(long)]
    tum: PathBuf,
    /// Trajectory output (TUM format).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    camera: CameraArgs,
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// Write a JSON report (pipeline, frames, keyframes, ms per frame and, for the BA tracker, per stage, ATE when there is ground truth).
    #[arg(long, value_name = "FILE")]
    report: Option<PathBuf>,
    /// Also build the 3DGS map, and after its final refinement write one render per keyframe at
    /// its estimated pose and the input size into this folder, named exactly like the keyframe's
    /// colour file (for evaluation against the inputs). Mapping on a CPU takes seconds per keyframe.
    #[arg(long)]
    render_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// Ground-truth trajectory (TUM format).
    #[arg(long)]
    gt: PathBuf,
    /// Estimated trajectory (TUM format).
    #[arg(long)]
    est: PathBuf,
    /// Align with scale (Sim(3), for monocular runs); default SE(3).
    #[arg(long)]
    sim3: bool,
    /// Largest timestamp difference of an associated pair, seconds.
    #[arg(long, default_value_t = DEFAULT_MAX_DT_S)]
    max_dt: f64,
}

#[derive(Debug, Args)]
struct SessionsArgs {
    #[command(flatten)]
    server: ServerArgs,
}

#[derive(Debug, Args)]
struct RenderArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// The session to render.
    #[arg(long)]
    session: String,
    /// `world_from_camera` as "tx ty tz qx qy qz qw" (TUM trajectory order; the session's world
    /// is its first camera).
    #[arg(long, allow_hyphen_values = true)]
    pose: String,
    /// PNG output.
    #[arg(long)]
    out: PathBuf,
    /// Image width (default: the session camera's); the intrinsics scale with it.
    #[arg(long)]
    width: Option<u32>,
}

#[derive(Debug, Args)]
#[command(after_help = "Examples:\n  \
    scout synth --list\n  \
    scout synth --preset big_movers --frames 90 --out /tmp/big_movers\n  \
    scout synth --preset blur_walk --width 640 --height 480 --seed 3 --out /tmp/blur_640\n\n\
    Each frame is a pure function of the preset, size, seed and index: the same command writes the same bytes.\n\
    Ground truth is exact (for blur_walk: the mid-exposure pose); masks/ marks every pixel showing a person.")]
struct SynthArgs {
    /// Scene preset (`--list` prints them all, each with a line on what it exercises).
    #[arg(long, default_value = "dynamic_walk")]
    preset: String,
    /// Number of frames (default: the preset's, 300 = 10 s at 30 Hz).
    #[arg(long)]
    frames: Option<usize>,
    /// Image width in pixels (default 320). The intrinsics scale with it: fx = 262.5 * W / 320,
    /// cx = W / 2 - 0.5 (written to calib.txt).
    #[arg(long, value_name = "W")]
    width: Option<u32>,
    /// Image height in pixels (default 240): fy = 262.5 * H / 240, cy = H / 2 - 0.5. Keep W:H at
    /// 4:3 for square pixels (fx = fy).
    #[arg(long, value_name = "H")]
    height: Option<u32>,
    /// Seed of the sensor noise, depth dropouts, hand jitter and exposure curve (default 7); the
    /// room, its textures and the people's paths are the same for every seed.
    #[arg(long, value_name = "S")]
    seed: Option<u64>,
    /// Print every preset name with its one-line description, and exit.
    #[arg(long)]
    list: bool,
    /// Output folder, created if missing (rgb/, depth/, masks/, static/, the lists, groundtruth.txt, calib.txt).
    #[arg(long, required_unless_present = "list")]
    out: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .init();
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(runtime) => runtime,
        Err(error) => {
            eprintln!("scout: cannot start the async runtime: {error}");
            return std::process::ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli.command)) {
        Ok(code) => code,
        Err(error) => {
            eprintln!("scout: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

async fn run(command: Command) -> anyhow::Result<std::process::ExitCode> {
    match command {
        Command::Demo(args) => demo(args).await,
        Command::Stream(args) => stream(args).await,
        Command::Run(args) => offline(args),
        Command::Eval(args) => eval(args),
        Command::Sessions(args) => sessions(args).await,
        Command::Render(args) => render(args).await,
        Command::Synth(args) => synth(args),
        Command::Score(args) => score(args),
        Command::Loadtest(args) => loadtest(args).await,
        Command::Health(args) => return health(args).await,
    }?;
    Ok(std::process::ExitCode::SUCCESS)
}

/// Exit 0 for SERVING, 1 for every other answer; errors also end in 1 (through `main`), since
/// Docker reserves 2 and probes only tell zero from non-zero.
async fn health(args: HealthArgs) -> anyhow::Result<std::process::ExitCode> {
    let timeout = std::time::Duration::from_secs_f64(args.timeout);
    let health = scout_client::health::check(&args.server, &args.tls.options(), &args.service, timeout).await?;
    println!("{}", health.name());
    Ok(if health == scout_client::health::Health::Serving {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    })
}

fn score(args: ScoreArgs) -> anyhow::Result<()> {
    let reference = match (&args.reference, &args.tum) {
        (Some(r), _) => r.clone(),
        (None, Some(seq)) => seq.join("static").join("rgb"),
        (None, None) => anyhow::bail!("give --tum SEQ or --reference DIR"),
    };
    let masks = args.masks.clone().or_else(|| args.tum.as_ref().map(|seq| seq.join("masks")));
    let inputs = args.tum.as_ref().map(|seq| seq.join("rgb"));
    let scores =
        scout_client::render_score::score_renders(&args.renders, &reference, masks.as_deref(), inputs.as_deref())?;
    println!("renders: {}", scores.renders);
    println!("PSNR static: {:.2} dB", scores.psnr_static_db);
    println!("SSIM static: {:.4}", scores.ssim_static);
    match scores.psnr_movers_db {
        Some((db, count)) => {
            println!("PSNR where movers were: {db:.2} dB ({count} renders)");
            if let Some(copy) = scores.input_copy_movers_db {
                println!("  a copy of the input there: {copy:.2} dB (the map beats it by {:.2} dB)", db - copy);
            }
        }
        None => println!("PSNR where movers were: - (no render shows a mover)"),
    }
    Ok(())
}

async fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let options = DemoOptions { preset: args.preset, frames: args.frames, out_dir: args.out_dir, quiet: args.quiet };
    let report = run_demo(&options).await?;
    println!("pipeline: {}", report.pipeline);
    let s = &report.stream;
    println!(
        "streamed {} frames of `{}` through gRPC in {:.1} s ({:.1} frames/s, mean latency {:.1} ms), {} keyframes",
        s.trajectory.len(),
        options.preset,
        s.elapsed.as_secs_f64(),
        s.trajectory.len() as f64 / s.elapsed.as_secs_f64().max(1e-9),
        s.mean_latency_ms,
        s.keyframes
    );
    println!(
        "ATE RMSE {:.4} m over {} frames (SE(3) alignment, exact ground truth)",
        report.ate.rmse_m, report.ate.matched
    );
    println!("trajectory:   {}", report.trajectory_path.display());
    println!("ground truth: {}", report.groundtruth_path.display());
    println!(
        "evaluate again with: scout eval --gt {} --est {}",
        report.groundtruth_path.display(),
        report.trajectory_path.display()
    );
    Ok(())
}

fn output_path(out: &Path, index: usize, total: usize) -> PathBuf {
    if total <= 1 {
        return out.to_path_buf();
    }
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "trajectory".into());
    let name = match out.extension() {
        Some(ext) => format!("{stem}.{index}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{index}"),
    };
    out.with_file_name(name)
}

async fn loadtest(args: LoadtestArgs) -> anyhow::Result<()> {
    let source: Arc<dyn FrameSource> = match &args.tum {
        Some(dir) => Arc::new(TumSource::open(dir, &args.camera.choice(), args.camera.depth_scale)?),
        None => Arc::new(SynthSource::preset(&args.synth, Some(args.frames))?),
    };
    let options = scout_client::loadtest::LoadtestOptions {
        servers: args.servers.clone(),
        token: args.access.token.clone(),
        tls: args.access.tls(),
        sessions: args.sessions,
        fps: args.fps,
        duration: std::time::Duration::from_secs(args.duration),
        session: args.pipeline.session_options()?,
        metrics_urls: args.metrics.iter().filter(|url| !url.is_empty()).cloned().collect(),
    };
    let camera = source.camera();
    eprintln!(
        "loadtest: {} sessions at {} frames/s for {} s against {}, {} ({}x{}, {} frames)",
        args.sessions,
        args.fps,
        args.duration,
        args.servers.join(", "),
        source.name(),
        camera.width,
        camera.height,
        source.len()
    );
    let progress = Arc::new(scout_client::loadtest::LoadtestProgress::default());
    let bar = seconds_progress(args.duration, args.quiet || args.json);
    let ticker = {
        let (bar, progress) = (bar.clone(), Arc::clone(&progress));
        tokio::spawn(async move {
            let started = std::time::Instant::now();
            loop {
                tokio::time::sleep(std::time::Duration::from_millis(250)).await;
                bar.set_position(started.elapsed().as_secs());
                bar.set_message(format!(
                    "{} sent, {} tracked, {} errors",
                    progress.sent.load(std::sync::atomic::Ordering::Relaxed),
                    progress.tracked.load(std::sync::atomic::Ordering::Relaxed),
                    progress.errors.load(std::sync::atomic::Ordering::Relaxed)
                ));
            }
        })
    };
    let report = scout_client::loadtest::run_loadtest(source, &options, progress).await;
    ticker.abort();
    bar.finish_and_clear();
    let report = report?;
    if args.json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.to_text());
    }
    Ok(())
}

async fn stream(args: StreamArgs) -> anyhow::Result<()> {
    if args.sessions == 0 {
        bail!("--sessions must be at least 1");
    }
    if args.render_dir.is_some() && args.sessions > 1 {
        bail!("--render-dir needs a single session: drop --sessions {} (or set it to 1)", args.sessions);
    }
    let tum = Arc::new(TumSource::open(&args.tum, &args.camera.choice(), args.camera.depth_scale)?);
    if let Some(dir) = &args.render_dir {
        create_render_dir(dir)?;
    }
    let source: Arc<dyn FrameSource> = tum.clone();
    let client = args.server.connect().await?;
    let mut session_options = args.pipeline.session_options()?;
    if args.render_dir.is_some() {
        session_options.pipeline.mapping = Some(true);
    }
    let stream_options =
        StreamOptions { realtime: args.realtime, send_depth: !args.pipeline.mono, ..StreamOptions::default() };
    let total = source.len() * args.sessions;
    let bar = frame_progress(total, "streaming", args.quiet);
    let started = std::time::Instant::now();
    let mut tasks = Vec::new();
    for index in 0..args.sessions {
        let mut client = client.clone();
        let source = Arc::clone(&source);
        let bar = bar.clone();
        let stream_options = stream_options.clone();
        let tum = Arc::clone(&tum);
        let render_dir = args.render_dir.clone();
        let keep_open = args.keep_open;
        let quiet = args.quiet;
        let session_options = session_options.clone();
        tasks.push(tokio::spawn(async move {
            let name = format!("{} #{index}", source.name());
            let session = open_session(&mut client, source.as_ref(), &name, &session_options).await?;
            if index == 0 {
                println!("pipeline: {}", session.pipeline_description);
            }
            let session_id = session.id;
            let last = std::sync::atomic::AtomicUsize::new(0);
            let progress = |done: usize| {
                let before = last.swap(done, std::sync::atomic::Ordering::Relaxed);
                bar.inc(done.saturating_sub(before) as u64);
            };
            let mut report = stream_session(&client, &session_id, source, &stream_options, &progress).await?;
            if let Some(dir) = &render_dir {
                // Finish (the final optimisation, the session stays open), render, then close;
                // the close skips the optimisation already done.
                bar.finish_and_clear();
                let renders = frame_progress(0, "rendering", quiet);
                let rendered = finish_and_render(&client, &session_id, &tum, dir, &|done, total| {
                    renders.set_length(total as u64);
                    renders.set_position(done as u64);
                })
                .await;
                renders.finish_and_clear();
                let rendered = match rendered {
                    Ok(rendered) => rendered,
                    Err(error) => {
                        // Do not leave the session open on the server.
                        let _ = close_session(&client, &session_id).await;
                        return Err(error);
                    }
                };
                println!("{} keyframe renders -> {}", rendered.written, dir.display());
            }
            if keep_open {
                report.trajectory = fetch_trajectory(&client, &session_id).await?;
                println!("session {session_id} left open (the server closes it when idle)");
                return Ok::<_, anyhow::Error>(report);
            }
            // Closing runs the final optimisation (unless finished above); its trajectory is the
            // one to keep.
            report.trajectory = close_session(&client, &session_id).await?;
            Ok::<_, anyhow::Error>(report)
        }));
    }
    let mut reports = Vec::new();
    for task in tasks {
        reports.push(task.await.context("stream task failed")??);
    }
    bar.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    let frames: usize = reports.iter().map(|r| r.trajectory.len()).sum();
    for (index, report) in reports.iter().enumerate() {
        let path = output_path(&args.out, index, args.sessions);
        write_trajectory(&path, &report.trajectory)?;
        println!(
            "session {}: {} frames, {} keyframes, mean latency {:.1} ms, {} reconnects -> {}",
            report.session_id,
            report.trajectory.len(),
            report.keyframes,
            report.mean_latency_ms,
            report.reconnects,
            path.display()
        );
        if let Some(s) = &report.mean_stage_ms {
            println!("  tracker {}", stage_breakdown(s, None));
        }
        if let Some(gt) = source.ground_truth() {
            let alignment = args.pipeline.alignment();
            let ate = absolute_trajectory_error(&gt, &report.trajectory, alignment, DEFAULT_MAX_DT_S)?;
            println!("  ATE RMSE {:.4} m over {} frames ({alignment:?} alignment)", ate.rmse_m, ate.matched);
        }
    }
    println!("{frames} frames in {elapsed:.1} s: {:.1} frames/s in total", frames as f64 / elapsed.max(1e-9));
    Ok(())
}

fn offline(args: RunArgs) -> anyhow::Result<()> {
    let source = TumSource::open(&args.tum, &args.camera.choice(), args.camera.depth_scale)?;
    let server_config = args.pipeline.server_config()?;
    let mut options = scout_server::options::SessionOptions::default();
    if let Some(dir) = &args.render_dir {
        create_render_dir(dir)?;
        options.mapping = Some(true);
    }
    let device = scout_server::options::Device::probe(&server_config, &options);
    let resolved =
        scout_server::options::ResolvedPipeline::resolve(&server_config, &options, args.pipeline.mono, device)?;
    let mut config = resolved.pipeline_config(&server_config);
    if let Some(mapping) = config.mapping.as_mut() {
        // Offline: every keyframe is mapped, the tracker waits for the mapper when it is behind.
        mapping.wait_for_mapper = true;
    }
    let description = resolved.describe();
    println!("pipeline: {description}");
    let camera = source.camera();
    let write_renders = |pipeline: &Pipeline| -> anyhow::Result<()> {
        let Some(map) = pipeline.map_handle() else { return Ok(()) };
        let Some(dir) = &args.render_dir else { return Ok(()) };
        let render_camera = scout_slam::geom::PinholeCamera { distortion: None, ..camera };
        let mut written = 0;
        for (index, result) in pipeline.trajectory().iter().enumerate().filter(|(_, r)| r.is_keyframe) {
            let Some(name) = render_file_name(&source, index) else {
                continue;
            };
            let view = map.render(render_camera, result.world_from_camera.inverse())?;
            let png = scout_slam::image::decode::encode_png_rgb(&view.color)?;
            write_render(dir, &name, &png)?;
            written += 1;
        }
        println!("{written} keyframe renders (mapped on {}) -> {}", map.status().backend, dir.display());
        Ok(())
    };
    let bar = frame_progress(source.len(), "tracking", args.quiet);
    let report = run_offline_then(&source, config, &|done| bar.set_position(done as u64), &write_renders)?;
    bar.finish_and_clear();
    write_trajectory(&args.out, &report.trajectory)?;
    let frames = report.trajectory.len();
    let per_frame = |ms: f64| ms / frames.max(1) as f64;
    println!(
        "{frames} frames, {} keyframes in {:.2} s; tracking {:.1} ms/frame ({:.1} frames/s), {} frames lost -> {}",
        report.keyframes,
        report.elapsed.as_secs_f64(),
        per_frame(report.tracking_ms),
        frames as f64 / report.elapsed.as_secs_f64().max(1e-9),
        report.lost_frames,
        args.out.display()
    );
    let stages = report.stage_ms.map(|total| total.per(frames));
    if let Some(s) = &stages {
        println!("{}", stage_breakdown(s, Some(per_frame(report.tracking_ms) - s.total_ms())));
    }
    let ate = match source.ground_truth() {
        Some(gt) => {
            let alignment = args.pipeline.alignment();
            let ate = absolute_trajectory_error(&gt, &report.trajectory, alignment, DEFAULT_MAX_DT_S)?;
            println!("ATE RMSE {:.4} m over {} frames ({alignment:?} alignment)", ate.rmse_m, ate.matched);
            Some(ate)
        }
        None => None,
    };
    if let Some(path) = &args.report {
        let quote = |text: &str| format!("\"{}\"", text.replace('\\', "\\\\").replace('"', "\\\""));
        let ate_m = ate.map_or("null".to_string(), |a| format!("{}", a.rmse_m));
        let stage_ms = stages.map_or("null".to_string(), |s| {
            let fields: Vec<String> = s.named().iter().map(|(name, ms)| format!("\"{name}\": {ms}")).collect();
            format!("{{{}}}", fields.join(", "))
        });
        let json = format!(
            "{{\"pipeline\": {}, \"profile\": {}, \"frames\": {frames}, \"keyframes\": {}, \"lost_frames\": {}, \
             \"elapsed_s\": {}, \"tracking_ms_per_frame\": {}, \"stage_ms_per_frame\": {stage_ms}, \
             \"frames_per_s\": {}, \"ate_rmse_m\": {ate_m}}}\n",
            quote(&description),
            quote(resolved.profile.as_str()),
            report.keyframes,
            report.lost_frames,
            report.elapsed.as_secs_f64(),
            per_frame(report.tracking_ms),
            frames as f64 / report.elapsed.as_secs_f64().max(1e-9),
        );
        std::fs::write(path, json).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

async fn render(args: RenderArgs) -> anyhow::Result<()> {
    let values: Vec<f64> = args
        .pose
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .with_context(|| format!("--pose {:?} must be 7 numbers: tx ty tz qx qy qz qw", args.pose))?;
    let [tx, ty, tz, qx, qy, qz, qw] = values[..] else {
        bail!("--pose needs 7 numbers (tx ty tz qx qy qz qw), got {}", values.len());
    };
    let pose = scout_proto::v1::Pose {
        translation: Some(scout_proto::v1::Vector3 { x: tx, y: ty, z: tz }),
        rotation: Some(scout_proto::v1::Quaternion { x: qx, y: qy, z: qz, w: qw }),
    };
    let mut client = args.server.connect().await?;
    let session = client
        .get_session(for_session(
            &args.session,
            scout_proto::v1::GetSessionRequest { session_id: args.session.clone() },
        ))
        .await
        .with_context(|| format!("session {} not found on {}", args.session, args.server.server))?
        .into_inner();
    let mut intrinsics = session.intrinsics.context("the session has no intrinsics")?;
    let (mut width, mut height) = (session.width, session.height);
    if let Some(w) = args.width {
        let scale = f64::from(w) / f64::from(width);
        intrinsics.fx *= scale;
        intrinsics.fy *= scale;
        intrinsics.cx = (intrinsics.cx + 0.5) * scale - 0.5;
        intrinsics.cy = (intrinsics.cy + 0.5) * scale - 0.5;
        (width, height) = (w, (f64::from(height) * scale).round() as u32);
    }
    intrinsics.distortion = None;
    let request = scout_proto::v1::RenderRequest {
        session_id: args.session.clone(),
        world_from_camera: Some(pose),
        intrinsics: Some(intrinsics),
        width,
        height,
        outputs: vec![scout_proto::v1::RenderOutput::Rgb as i32],
        encoding: scout_proto::v1::ImageEncoding::Png as i32,
        keyframe: None,
    };
    let response = client.render(for_session(&args.session, request)).await.context("Render failed")?.into_inner();
    std::fs::write(&args.out, &response.rgb).with_context(|| format!("cannot write {}", args.out.display()))?;
    println!("{width}x{height} render of map version {} -> {}", response.map_version, args.out.display());
    Ok(())
}

fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let gt = read_trajectory(&args.gt)?;
    let est = read_trajectory(&args.est)?;
    let alignment = if args.sim3 { Alignment::Sim3 } else { Alignment::Se3 };
    let result = absolute_trajectory_error(&gt, &est, alignment, args.max_dt)?;
    print!("{}", format_ate(&result, alignment));
    Ok(())
}

async fn sessions(args: SessionsArgs) -> anyhow::Result<()> {
    let mut client = args.server.connect().await?;
    let sessions = client
        .list_sessions(scout_proto::v1::ListSessionsRequest {})
        .await
        .context("ListSessions failed")?
        .into_inner()
        .sessions;
    if sessions.is_empty() {
        println!("no open sessions on {}", args.server.server);
        return Ok(());
    }
    println!("{:<32}  {:<24}  {:>9}  {:>7}  {:>9}  {:>6}", "ID", "NAME", "SIZE", "FRAMES", "KEYFRAMES", "STREAM");
    for s in sessions {
        println!(
            "{:<32}  {:<24}  {:>9}  {:>7}  {:>9}  {:>6}",
            s.id,
            s.name,
            format!("{}x{}", s.width, s.height),
            s.frames_tracked,
            s.keyframes,
            if s.streaming { "yes" } else { "no" }
        );
    }
    Ok(())
}

fn synth(args: SynthArgs) -> anyhow::Result<()> {
    use scout_synth::{PRESETS, SynthConfig, Synthesizer, preset_description, write_tum};
    if args.list {
        let width = PRESETS.iter().map(|name| name.len()).max().unwrap_or(0);
        for name in PRESETS {
            println!("{name:width$}  {}", preset_description(name).unwrap_or(""));
        }
        return Ok(());
    }
    let Some(out) = args.out else { bail!("--out is required (or --list to see the presets)") };
    let mut config = SynthConfig::preset(&args.preset).with_context(|| {
        format!("unknown scene preset {:?}; known: {} (--list describes them)", args.preset, PRESETS.join(", "))
    })?;
    if let Some(frames) = args.frames {
        config.frames = frames;
    }
    if let Some(width) = args.width {
        config.width = width;
    }
    if let Some(height) = args.height {
        config.height = height;
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    let synth = Synthesizer::new(config).context("cannot generate this scene")?;
    let bar = frame_progress(synth.len(), "rendering", false);
    write_tum(&synth, &out, &mut |done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    let config = synth.config();
    println!(
        "wrote {} frames of `{}` ({}x{}, seed {}) to {}",
        synth.len(),
        args.preset,
        config.width,
        config.height,
        config.seed,
        out.display()
    );
    Ok(())
}
