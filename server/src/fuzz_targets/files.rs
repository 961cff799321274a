//! Configuration parsing: `config_toml` (a `scout.toml` through [`Config::from_toml_text`]'s
//! path, with `--set` overrides) and `tenants_toml` (a tenants file through
//! [`TenantsFile::parse`]).
//!
//! Both check that what was accepted is written back in a form that reads back the same: the
//! server prints its effective configuration, and `scout-server tenant` rewrites the tenants
//! file it parsed.

use std::path::Path;

use super::Outcome;
use crate::config::Config;
use crate::tenants::TenantsFile;

/// A configuration file, then (after the first NUL byte) `key=value` override lines.
pub fn config_toml(data: &[u8]) -> Outcome {
    let Ok(text) = std::str::from_utf8(data) else { return Outcome::Rejected };
    let (file, overrides) = text.split_once('\0').unwrap_or((text, ""));
    let overrides: Vec<(String, String)> = overrides
        .lines()
        .map(|line| line.split_once('=').unwrap_or((line, "")))
        .map(|(key, value)| (key.to_string(), value.to_string()))
        .collect();
    let loaded = Config::load_text(Some((file, "fuzz.toml")), std::iter::empty(), &overrides);
    if let Ok(config) = &loaded {
        let shown = config.to_toml();
        let again = Config::from_toml_text(&shown, "shown.toml");
        let again = again.unwrap_or_else(|e| panic!("the effective configuration does not load back: {e}\n{shown}"));
        assert_eq!(again.to_toml(), shown, "the effective configuration reads back the same");
    }
    loaded.into()
}

/// A tenants file.
pub fn tenants_toml(data: &[u8]) -> Outcome {
    let Ok(text) = std::str::from_utf8(data) else { return Outcome::Rejected };
    let parsed = TenantsFile::parse(text, Path::new("tenants.toml"));
    if let Ok(file) = &parsed {
        let written = file.to_toml().unwrap_or_else(|e| panic!("an accepted tenants file cannot be written: {e}"));
        let back = TenantsFile::parse(&written, Path::new("written.toml"));
        assert_eq!(back.ok().as_ref(), Some(file), "a rewritten tenants file reads back the same");
    }
    parsed.into()
}
