//! Locates the shared test datasets, so tests in any worktree or CI checkout find them.

use std::path::PathBuf;

/// Environment variable that overrides where the TUM fr1/desk 9-frame fixture lives.
pub const TUM_FIXTURE_ENV: &str = "SCOUT_TUM_FIXTURE";

/// The 9-frame TUM fr1/desk fixture: `$SCOUT_TUM_FIXTURE` if set, else
/// `<scout-slam>/../../shared/data/tum_fr1_desk_9` (CI clones the repo next to `shared/`).
/// `None` when the folder does not exist.
pub fn tum_fr1_desk_9() -> Option<PathBuf> {
    let path = match std::env::var_os(TUM_FIXTURE_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/tum_fr1_desk_9"),
    };
    path.is_dir().then_some(path)
}
