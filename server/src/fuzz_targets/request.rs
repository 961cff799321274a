//! Proto-to-engine conversion: `create_session` (a CreateSessionRequest through
//! [`crate::wire::session_request`] and the pipeline resolution a new session goes through),
//! `render_request` (a RenderRequest through [`crate::wire::render_query`]) and
//! `session_options` (`key=value` lines through [`SessionOptions::set`], as `--set` gives them).
//!
//! Each checks what the server relies on: resolved options survive their proto spelling and
//! resolve to the same pipeline again, since Session reports and checkpoints keep them that way.

use prost::Message;
use scout_proto::v1;

use super::Outcome;
use crate::config::Config;
use crate::manager::session_spec;
use crate::options::{Device, ResolvedPipeline, SessionOptions};
use crate::spec::{InputKind, SessionSettings};
use crate::wire;

/// Resolves `options` for `settings` as a server on a CPU and one on a GPU would, and checks
/// that the explicit options of each result resolve to it again and survive the proto.
fn resolve_everywhere(config: &Config, settings: &SessionSettings, options: &SessionOptions) -> Outcome {
    let mut outcome = Outcome::Rejected;
    for gpu in [false, true] {
        let device = Device { gpu };
        let Ok(spec) = session_spec(config, settings.clone(), options, device) else { continue };
        outcome = Outcome::Accepted;
        let explicit = spec.resolved.to_options();
        let monocular = settings.input_kind == InputKind::Rgb;
        let again = ResolvedPipeline::resolve(config, &explicit, monocular, device);
        assert_eq!(again.as_ref().ok(), Some(&spec.resolved), "explicit options resolve to the same pipeline");
        let (pipeline, tracker) = wire::options_to_proto(&explicit);
        let request = v1::CreateSessionRequest { pipeline, tracker, ..Default::default() };
        let back = wire::session_options(&request);
        assert_eq!(back.as_ref().ok(), Some(&explicit), "explicit options survive their proto spelling");
    }
    outcome
}

/// A CreateSession request, converted and resolved against the default configuration.
pub fn create_session(data: &[u8]) -> Outcome {
    let Ok(request) = v1::CreateSessionRequest::decode(data) else { return Outcome::Rejected };
    // The options alone, as the handler's error path reads them before the rest is checked.
    let _ = wire::session_options(&request);
    match wire::session_request(request) {
        Ok(domain) => resolve_everywhere(&Config::default(), &domain.settings, &domain.options),
        Err(_) => Outcome::Rejected,
    }
}

/// A Render request, checked against the default render size limit.
pub fn render_request(data: &[u8]) -> Outcome {
    let Ok(request) = v1::RenderRequest::decode(data) else { return Outcome::Rejected };
    let query = wire::render_query(&request, Config::default().mapping.max_render_pixels);
    if let Ok(query) = &query {
        assert!((1..=wire::MAX_RENDER_OUTPUTS).contains(&query.outputs.len()), "one to three outputs");
        assert!(!query.outputs.contains(&v1::RenderOutput::Unspecified));
    }
    query.into()
}

/// `key=value` lines set on one SessionOptions (the input's first byte picks RGB or RGB-D),
/// then resolved; every line must be accepted.
pub fn session_options(data: &[u8]) -> Outcome {
    let Some((&kind, text)) = data.split_first() else { return Outcome::Rejected };
    let Ok(text) = std::str::from_utf8(text) else { return Outcome::Rejected };
    let mut options = SessionOptions::default();
    for line in text.lines() {
        let (key, value) = line.split_once('=').unwrap_or((line, ""));
        if options.set(key, value).is_err() {
            return Outcome::Rejected;
        }
    }
    let Ok(camera) = scout_slam::geom::PinholeCamera::new(500.0, 500.0, 320.0, 240.0, 640, 480) else {
        return Outcome::Rejected;
    };
    let input_kind = if kind.is_multiple_of(2) { InputKind::Rgbd } else { InputKind::Rgb };
    let settings = SessionSettings {
        name: String::new(),
        camera,
        input_kind,
        depth_scale: wire::DEFAULT_DEPTH_SCALE,
        uncertainty_encoding: crate::spec::MapEncoding::Png8,
    };
    resolve_everywhere(&Config::default(), &settings, &options)
}
