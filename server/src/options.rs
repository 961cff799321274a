//! What a session runs: the options it asks for, the server's defaults and ceilings, and the
//! engine configuration they resolve to.
//!
//! One function, [`ResolvedPipeline::resolve`], turns a session's [`SessionOptions`] and the
//! server's [`Config`] into what runs; the server's CreateSession, checkpoint restore and
//! `scout run` all call it, so `scout run` with no flags runs exactly what a default server
//! session runs. The rules:
//! - the profile is `scout` (SCOUT-SLAM: bundle adjustment with dual uncertainty) unless the
//!   session or `pipeline.profile` says `fast` (the odometry, which needs depth); RGB sessions
//!   always run `scout`;
//! - a session may turn uncertainty or mapping off, and on only where the server allows it:
//!   `uncertainty.enabled = false` and `mapping.enabled = false` forbid them (the refusal names
//!   the key); `mapping.enabled = "auto"` maps by default only where a real GPU was found;
//! - every tracker setting, from the server's file or the session, is checked against its range
//!   ([`TrackerConfig`] for `scout`, [`OdometrySection`] for `fast`), and a setting of the tracker
//!   that does not run is refused rather than ignored.

use std::path::PathBuf;

use scout_slam::gpu::RasterizerChoice;
use scout_slam::map::MapperConfig;
use scout_slam::pipeline::{MappingSettings, ModelPaths, PipelineConfig, TrackerKind};
use scout_slam::track::bundle::PhotometricRefinement;
use scout_slam::track::uncertainty::TrackUncertaintyConfig;

use crate::config::{ConfidenceRule, Config, MapperPresetChoice, MappingMode, OdometrySection, Profile, TrackerConfig};
use crate::error::ServerError;

/// Overrides of the `scout` profile's tracker; `None` keeps the server's value.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BundleOverrides {
    /// `tracker.keyframe_flow_px`.
    pub keyframe_flow_px: Option<f64>,
    /// `tracker.max_frames_between_keyframes`.
    pub max_frames_between_keyframes: Option<u32>,
    /// `tracker.window`.
    pub window: Option<u32>,
    /// `tracker.motion_iterations`.
    pub motion_iterations: Option<u32>,
    /// `tracker.pyramid_levels`.
    pub pyramid_levels: Option<u32>,
    /// `tracker.max_depth_m`.
    pub max_depth_m: Option<f64>,
    /// `tracker.photometric_refinement`.
    pub photometric_refinement: Option<bool>,
}

/// Overrides of the `fast` profile's odometry; `None` keeps the server's value.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OdometryOverrides {
    /// `odometry.keyframe_flow_px`.
    pub keyframe_flow_px: Option<f64>,
    /// `odometry.max_depth_m`.
    pub max_depth_m: Option<f64>,
    /// `odometry.pyramid_levels`.
    pub pyramid_levels: Option<u32>,
    /// `odometry.iterations_per_level`.
    pub iterations_per_level: Option<u32>,
}

impl OdometryOverrides {
    /// True when nothing is overridden.
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }
}

/// What a session asks for; every `None` takes the server's default.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionOptions {
    /// `scout` or `fast`.
    pub profile: Option<Profile>,
    /// Uncertainty-weighted BA (`scout` only).
    pub uncertainty: Option<bool>,
    /// How `u_track` becomes a weight.
    pub confidence: Option<ConfidenceRule>,
    /// Build a map.
    pub mapping: Option<bool>,
    /// The mapper's preset.
    pub mapping_preset: Option<MapperPresetChoice>,
    /// The `scout` profile's tracker.
    pub tracker: BundleOverrides,
    /// The `fast` profile's odometry.
    pub odometry: OdometryOverrides,
}

/// The keys `scout stream --set` (and a session options file) accepts: the server's config
/// keys a session may choose for itself.
pub const SESSION_KEYS: &[&str] = &[
    "pipeline.profile",
    "uncertainty.enabled",
    "uncertainty.confidence",
    "mapping.enabled",
    "mapping.preset",
    "tracker.keyframe_flow_px",
    "tracker.max_frames_between_keyframes",
    "tracker.window",
    "tracker.motion_iterations",
    "tracker.pyramid_levels",
    "tracker.max_depth_m",
    "tracker.photometric_refinement",
    "odometry.keyframe_flow_px",
    "odometry.max_depth_m",
    "odometry.pyramid_levels",
    "odometry.iterations_per_level",
];

impl SessionOptions {
    /// Sets one of [`SESSION_KEYS`] from its text, as `--set key=value` gives it.
    pub fn set(&mut self, key: &str, value: &str) -> Result<(), ServerError> {
        let bad = |what: &str| ServerError::InvalidArgument(format!("{key} = {value:?}: {what}"));
        let float = || value.parse::<f64>().map_err(|_| bad("expected a number"));
        let int = || value.parse::<u32>().map_err(|_| bad("expected a whole number"));
        let flag = || match value {
            "true" | "on" => Ok(true),
            "false" | "off" => Ok(false),
            _ => Err(bad("expected true or false")),
        };
        match key {
            "pipeline.profile" => self.profile = Some(value.parse().map_err(|e: String| bad(&e))?),
            "uncertainty.enabled" => self.uncertainty = Some(flag()?),
            "uncertainty.confidence" => {
                self.confidence = Some(match value {
                    "code" => ConfidenceRule::Code,
                    "paper" => ConfidenceRule::Paper,
                    _ => return Err(bad("expected code or paper")),
                })
            }
            "mapping.enabled" => self.mapping = Some(flag()?),
            "mapping.preset" => {
                self.mapping_preset = match value {
                    "auto" => None,
                    "paper" => Some(MapperPresetChoice::Paper),
                    "cpu" => Some(MapperPresetChoice::Cpu),
                    _ => return Err(bad("expected auto, paper or cpu")),
                }
            }
            "tracker.keyframe_flow_px" => self.tracker.keyframe_flow_px = Some(float()?),
            "tracker.max_frames_between_keyframes" => self.tracker.max_frames_between_keyframes = Some(int()?),
            "tracker.window" => self.tracker.window = Some(int()?),
            "tracker.motion_iterations" => self.tracker.motion_iterations = Some(int()?),
            "tracker.pyramid_levels" => self.tracker.pyramid_levels = Some(int()?),
            "tracker.max_depth_m" => self.tracker.max_depth_m = Some(float()?),
            "tracker.photometric_refinement" => self.tracker.photometric_refinement = Some(flag()?),
            "odometry.keyframe_flow_px" => self.odometry.keyframe_flow_px = Some(float()?),
            "odometry.max_depth_m" => self.odometry.max_depth_m = Some(float()?),
            "odometry.pyramid_levels" => self.odometry.pyramid_levels = Some(int()?),
            "odometry.iterations_per_level" => self.odometry.iterations_per_level = Some(int()?),
            _ => {
                return Err(ServerError::InvalidArgument(format!(
                    "`{key}` is not a per-session key; a session may set: {}",
                    SESSION_KEYS.join(", ")
                )));
            }
        }
        Ok(())
    }
}

/// What the device offers the pipeline: whether a real GPU adapter was found (mapping's
/// `auto`, the default preset).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Device {
    /// A real (not CPU-driver) GPU adapter exists.
    pub gpu: bool,
}

impl Device {
    /// Probes for a real GPU adapter when the answer matters (mapping's `auto` default, or a
    /// session that maps with the `auto` preset), as the server does at start-up; logs which.
    pub fn probe(config: &Config, options: &SessionOptions) -> Self {
        let matters = match (config.mapping.enabled, options.mapping) {
            (MappingMode::Off, _) | (_, Some(false)) => false,
            (MappingMode::Auto, None) => true,
            _ => options.mapping_preset.is_none() && config.mapping.preset.choice().is_none(),
        };
        if !matters {
            return Self { gpu: false };
        }
        if matches!(config.mapping.rasterizer, RasterizerChoice::Cpu | RasterizerChoice::Reference) {
            tracing::info!(rasterizer = ?config.mapping.rasterizer, "mapping on the CPU as configured");
            return Self { gpu: false };
        }
        let gpu = match scout_slam::gpu::AdapterSummary::probe() {
            Ok(summary) if !summary.is_cpu => {
                tracing::info!(adapter = %summary.name, backend = %summary.backend, "GPU adapter found");
                true
            }
            Ok(summary) => {
                tracing::info!(adapter = %summary.name, "only a CPU adapter: mapping uses the CPU rasteriser");
                false
            }
            Err(error) => {
                tracing::info!(%error, "no GPU adapter: mapping uses the CPU rasteriser");
                false
            }
        };
        Self { gpu }
    }
}

/// What a session runs, every choice made (checkpoints keep it as it is).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResolvedPipeline {
    /// The profile.
    pub profile: Profile,
    /// Colour only (always `scout`).
    pub monocular: bool,
    /// Uncertainty-weighted BA with this confidence rule; `None`: uniform weights (or `fast`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<ConfidenceRule>,
    /// The mapper preset when the session maps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mapping: Option<MapperPresetChoice>,
    /// The `scout` tracker's settings.
    pub tracker: TrackerConfig,
    /// The `fast` odometry's settings.
    pub odometry: OdometrySection,
    /// DINOv2 is configured (else the classical descriptor): the server's models, not the
    /// session's choice, so a checkpoint does not keep it.
    #[serde(skip)]
    pub dinov2: bool,
}

impl ResolvedPipeline {
    /// Resolves `options` against `config` for a session of `monocular` input on `device`
    /// (see the module doc for the rules).
    pub fn resolve(
        config: &Config,
        options: &SessionOptions,
        monocular: bool,
        device: Device,
    ) -> Result<Self, ServerError> {
        let profile = match (options.profile, monocular) {
            (Some(Profile::Fast), true) => {
                return Err(ServerError::InvalidArgument(
                    "the fast profile (odometry) needs depth; an RGB session runs the scout profile".into(),
                ));
            }
            (_, true) => Profile::Scout,
            (Some(profile), false) => profile,
            (None, false) => config.pipeline.profile,
        };
        let uncertainty = match (profile, options.uncertainty) {
            (Profile::Fast, Some(true)) => {
                return Err(ServerError::InvalidArgument(
                    "uncertainty needs the scout profile (the fast profile's odometry has none)".into(),
                ));
            }
            (Profile::Fast, _) | (Profile::Scout, Some(false)) => false,
            (Profile::Scout, Some(true)) if !config.uncertainty.enabled => {
                return Err(ServerError::FailedPrecondition(
                    "this server does not allow uncertainty (uncertainty.enabled = false)".into(),
                ));
            }
            (Profile::Scout, _) => config.uncertainty.enabled,
        };
        let mapping = match (config.mapping.enabled, options.mapping) {
            (MappingMode::Off, Some(true)) => {
                return Err(ServerError::FailedPrecondition(
                    "this server does not allow mapping: start it with mapping.enabled = true or \"auto\" \
                     (SCOUT_MAPPING_ENABLED=auto)"
                        .into(),
                ));
            }
            (_, Some(wanted)) => wanted,
            (MappingMode::Off, None) => false,
            (MappingMode::On, None) => true,
            (MappingMode::Auto, None) => device.gpu,
        };
        let preset = options.mapping_preset.or(config.mapping.preset.choice()).unwrap_or(if device.gpu {
            MapperPresetChoice::Paper
        } else {
            MapperPresetChoice::Cpu
        });
        if !mapping && options.mapping_preset.is_some() {
            return Err(ServerError::InvalidArgument("mapping_preset is set but the session does not map".into()));
        }
        let t = &options.tracker;
        let c = &config.tracker;
        let tracker = TrackerConfig {
            keyframe_flow_px: t.keyframe_flow_px.unwrap_or(c.keyframe_flow_px),
            max_frames_between_keyframes: t.max_frames_between_keyframes.unwrap_or(c.max_frames_between_keyframes),
            window: t.window.unwrap_or(c.window),
            motion_iterations: t.motion_iterations.unwrap_or(c.motion_iterations),
            pyramid_levels: t.pyramid_levels.unwrap_or(c.pyramid_levels),
            max_depth_m: t.max_depth_m.unwrap_or(c.max_depth_m),
            photometric_refinement: t.photometric_refinement.unwrap_or(c.photometric_refinement),
        };
        let o = &options.odometry;
        let c = &config.odometry;
        let odometry = OdometrySection {
            keyframe_flow_px: o.keyframe_flow_px.unwrap_or(c.keyframe_flow_px),
            max_depth_m: o.max_depth_m.unwrap_or(c.max_depth_m),
            pyramid_levels: o.pyramid_levels.unwrap_or(c.pyramid_levels),
            iterations_per_level: o.iterations_per_level.unwrap_or(c.iterations_per_level),
        };
        match profile {
            Profile::Scout if !o.is_empty() => {
                return Err(ServerError::InvalidArgument(
                    "tracker overrides (keyframe_flow_px, max_depth_m, pyramid_levels, iterations_per_level) tune \
                     the fast profile's odometry; this session runs the scout profile: set pipeline.tracker instead"
                        .into(),
                ));
            }
            Profile::Fast if *t != BundleOverrides::default() => {
                return Err(ServerError::InvalidArgument(
                    "pipeline.tracker tunes the scout profile's bundle adjustment; this session runs the fast \
                     profile: set tracker (the odometry's overrides) instead"
                        .into(),
                ));
            }
            _ => {}
        }
        tracker.check().map_err(ServerError::InvalidArgument)?;
        odometry.check().map_err(ServerError::InvalidArgument)?;
        Ok(Self {
            profile,
            monocular,
            uncertainty: uncertainty.then_some(options.confidence.unwrap_or(config.uncertainty.confidence)),
            mapping: mapping.then_some(preset),
            tracker,
            odometry,
            dinov2: !config.models.dinov2.is_empty(),
        })
    }

    /// The engine configuration: these choices plus the server's models and mapping queue.
    pub fn pipeline_config(&self, config: &Config) -> PipelineConfig {
        let path = |p: &str| (!p.is_empty()).then(|| PathBuf::from(p));
        let models = &config.models;
        let mut pipeline = PipelineConfig {
            tracker: match self.profile {
                Profile::Scout => TrackerKind::Bundle,
                Profile::Fast => TrackerKind::Odometry,
            },
            monocular: self.monocular,
            models: ModelPaths {
                onnxruntime_library: path(&models.onnxruntime_library),
                dinov2: path(&models.dinov2),
                metric_depth: path(&models.metric_depth),
            },
            ..PipelineConfig::default()
        };
        let t = &self.tracker;
        let bundle = &mut pipeline.bundle;
        bundle.keyframe_flow_px = t.keyframe_flow_px;
        bundle.max_frames_between_keyframes = t.max_frames_between_keyframes as usize;
        bundle.window = t.window as usize;
        bundle.motion_iterations = t.motion_iterations;
        bundle.pyramid_levels = t.pyramid_levels as usize;
        bundle.max_depth_m = t.max_depth_m as f32;
        bundle.photometric_refinement = t.photometric_refinement.then(PhotometricRefinement::default);
        bundle.uncertainty = self.uncertainty.map(|rule| {
            let mut u = TrackUncertaintyConfig::default();
            u.confidence.rule = rule;
            u
        });
        let o = &self.odometry;
        let odometry = &mut pipeline.odometry;
        odometry.keyframe_flow_px = o.keyframe_flow_px;
        odometry.max_depth_m = o.max_depth_m;
        odometry.pyramid_levels = o.pyramid_levels;
        odometry.iterations_per_level = o.iterations_per_level;
        pipeline.mapping = self.mapping.map(|preset| MappingSettings {
            config: Some(match preset {
                MapperPresetChoice::Paper => MapperConfig::paper(),
                MapperPresetChoice::Cpu => MapperConfig::cpu(),
            }),
            inbox: config.mapping.inbox,
            wait_for_mapper: config.mapping.wait_for_mapper,
            rasterizer: config.mapping.rasterizer,
            ..MappingSettings::default()
        });
        pipeline
    }

    /// Every choice as explicit options (what Session reports and a checkpoint keeps).
    pub fn to_options(&self) -> SessionOptions {
        let t = &self.tracker;
        let o = &self.odometry;
        let scout = self.profile == Profile::Scout;
        SessionOptions {
            profile: Some(self.profile),
            uncertainty: Some(self.uncertainty.is_some()),
            confidence: self.uncertainty,
            mapping: Some(self.mapping.is_some()),
            mapping_preset: self.mapping,
            tracker: if scout {
                BundleOverrides {
                    keyframe_flow_px: Some(t.keyframe_flow_px),
                    max_frames_between_keyframes: Some(t.max_frames_between_keyframes),
                    window: Some(t.window),
                    motion_iterations: Some(t.motion_iterations),
                    pyramid_levels: Some(t.pyramid_levels),
                    max_depth_m: Some(t.max_depth_m),
                    photometric_refinement: Some(t.photometric_refinement),
                }
            } else {
                BundleOverrides::default()
            },
            odometry: if scout {
                OdometryOverrides::default()
            } else {
                OdometryOverrides {
                    keyframe_flow_px: Some(o.keyframe_flow_px),
                    max_depth_m: Some(o.max_depth_m),
                    pyramid_levels: Some(o.pyramid_levels),
                    iterations_per_level: Some(o.iterations_per_level),
                }
            },
        }
    }

    /// The pipeline in words, as the log, `scout run` and Session show it.
    pub fn describe(&self) -> String {
        let mapping = match self.mapping {
            None => "mapping off".to_string(),
            Some(MapperPresetChoice::Paper) => "mapping on (paper preset)".to_string(),
            Some(MapperPresetChoice::Cpu) => "mapping on (cpu preset)".to_string(),
        };
        match self.profile {
            Profile::Fast => format!("fast profile: dense RGB-D odometry, not SCOUT-SLAM; {mapping}"),
            Profile::Scout => {
                let input = if self.monocular { "monocular" } else { "RGB-D" };
                let uncertainty = match self.uncertainty {
                    None => "uniform weights (uncertainty off)".to_string(),
                    Some(rule) => format!(
                        "dual uncertainty ({} features, {} confidence rule)",
                        if self.dinov2 { "DINOv2" } else { "classical" },
                        match rule {
                            ConfidenceRule::Code => "code",
                            ConfidenceRule::Paper => "paper",
                        }
                    ),
                };
                let refinement = if self.tracker.photometric_refinement && !self.monocular {
                    "; dense photometric refinement of frame poses"
                } else {
                    ""
                };
                format!("SCOUT-SLAM ({input} bundle adjustment, {uncertainty}{refinement}; {mapping})")
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const CPU: Device = Device { gpu: false };
    const GPU: Device = Device { gpu: true };

    fn resolve(config: &Config, options: &SessionOptions, device: Device) -> Result<ResolvedPipeline, ServerError> {
        ResolvedPipeline::resolve(config, options, false, device)
    }

    #[test]
    fn the_default_is_scout_slam_with_uncertainty_and_mapping_where_a_gpu_is() {
        let config = Config::default();
        let cpu = resolve(&config, &SessionOptions::default(), CPU).unwrap();
        assert_eq!(cpu.profile, Profile::Scout);
        assert_eq!(cpu.uncertainty, Some(ConfidenceRule::Code));
        assert_eq!(cpu.mapping, None);
        let pipeline = cpu.pipeline_config(&config);
        assert_eq!(pipeline.tracker, TrackerKind::Bundle);
        assert!(pipeline.bundle.uncertainty.is_some());
        assert!(
            cpu.describe().starts_with("SCOUT-SLAM (RGB-D bundle adjustment, dual uncertainty"),
            "{}",
            cpu.describe()
        );
        let gpu = resolve(&config, &SessionOptions::default(), GPU).unwrap();
        assert_eq!(gpu.mapping, Some(MapperPresetChoice::Paper));
        let asked = SessionOptions { mapping: Some(true), ..Default::default() };
        assert_eq!(resolve(&config, &asked, CPU).unwrap().mapping, Some(MapperPresetChoice::Cpu));
    }

    #[test]
    fn less_than_allowed_is_granted_more_is_refused_naming_the_key() {
        let mut config = Config::default();
        let off = SessionOptions { uncertainty: Some(false), mapping: Some(false), ..Default::default() };
        let resolved = resolve(&config, &off, GPU).unwrap();
        assert_eq!((resolved.uncertainty, resolved.mapping), (None, None));
        config.uncertainty.enabled = false;
        config.mapping.enabled = MappingMode::Off;
        let on = SessionOptions { uncertainty: Some(true), ..Default::default() };
        let error = resolve(&config, &on, CPU).unwrap_err();
        assert!(matches!(&error, ServerError::FailedPrecondition(m) if m.contains("uncertainty.enabled")), "{error}");
        let map = SessionOptions { mapping: Some(true), ..Default::default() };
        let error = resolve(&config, &map, CPU).unwrap_err();
        assert!(matches!(&error, ServerError::FailedPrecondition(m) if m.contains("mapping.enabled")), "{error}");
    }

    #[test]
    fn overrides_reach_the_tracker_that_runs_and_others_are_refused() {
        let config = Config::default();
        let mut options = SessionOptions::default();
        options.set("tracker.window", "12").unwrap();
        options.set("tracker.keyframe_flow_px", "4.5").unwrap();
        let pipeline = resolve(&config, &options, CPU).unwrap().pipeline_config(&config);
        assert_eq!((pipeline.bundle.window, pipeline.bundle.keyframe_flow_px), (12, 4.5));
        let default_refinement = config.tracker.photometric_refinement;
        assert_eq!(pipeline.bundle.photometric_refinement.is_some(), default_refinement);
        options.set("tracker.photometric_refinement", if default_refinement { "off" } else { "on" }).unwrap();
        let toggled = resolve(&config, &options, CPU).unwrap();
        assert_eq!(toggled.pipeline_config(&config).bundle.photometric_refinement.is_some(), !default_refinement);
        assert_eq!(toggled.describe().contains("dense photometric refinement"), !default_refinement);
        let mut wrong = SessionOptions::default();
        wrong.set("odometry.pyramid_levels", "2").unwrap();
        assert!(matches!(resolve(&config, &wrong, CPU), Err(ServerError::InvalidArgument(_))));
        wrong.set("pipeline.profile", "fast").unwrap();
        let fast = resolve(&config, &wrong, CPU).unwrap();
        assert_eq!(fast.pipeline_config(&config).odometry.pyramid_levels, 2);
        assert!(fast.describe().contains("not SCOUT-SLAM"));
        options.set("pipeline.profile", "fast").unwrap();
        assert!(matches!(resolve(&config, &options, CPU), Err(ServerError::InvalidArgument(_))));
    }

    #[test]
    fn out_of_range_settings_name_the_key_and_the_range() {
        let config = Config::default();
        let mut options = SessionOptions::default();
        options.set("tracker.window", "1000000").unwrap();
        let error = resolve(&config, &options, CPU).unwrap_err().to_string();
        assert!(error.contains("tracker.window") && error.contains("[3, 100]"), "{error}");
        assert!(SessionOptions::default().set("listen", "x").is_err());
        assert!(SessionOptions::default().set("tracker.window", "many").is_err());
    }

    #[test]
    fn rgb_sessions_run_scout_and_refuse_fast() {
        let mut config = Config::default();
        config.pipeline.profile = Profile::Fast;
        let resolved = ResolvedPipeline::resolve(&config, &SessionOptions::default(), true, CPU).unwrap();
        assert_eq!(resolved.profile, Profile::Scout);
        assert!(resolved.describe().contains("monocular"));
        let fast = SessionOptions { profile: Some(Profile::Fast), ..Default::default() };
        assert!(ResolvedPipeline::resolve(&config, &fast, true, CPU).is_err());
    }
}
