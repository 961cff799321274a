//! Locates the shared test datasets, so tests in any worktree or CI checkout find them.

use std::path::PathBuf;

/// Environment variable that overrides where the TUM fr1/desk 9-frame fixture lives.
pub const TUM_FIXTURE_ENV: &str = "SCOUT_TUM_FIXTURE";

/// The 9-frame TUM fr1/desk fixture (CC BY 4.0, vendored in `tests/data/`):
/// `$SCOUT_TUM_FIXTURE` if set, else the repository copy, else the team's shared copy in
/// `../shared/data`. `None` when none of them exists.
pub fn tum_fr1_desk_9() -> Option<PathBuf> {
    if let Some(path) = std::env::var_os(TUM_FIXTURE_ENV).filter(|p| !p.is_empty()) {
        let path = PathBuf::from(path);
        return path.is_dir().then_some(path);
    }
    let crate_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    [crate_dir.join("../tests/data/tum_fr1_desk_9"), crate_dir.join("../../shared/data/tum_fr1_desk_9")]
        .into_iter()
        .find(|path| path.is_dir())
}
