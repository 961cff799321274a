//! Replays the committed fuzz inputs: every seed in `fuzz/corpus/<target>/` must return and be
//! accepted (a seed that is refused no longer reaches the code behind the first check), and
//! every minimised finding in `fuzz/regressions/<target>/` must return.

use std::path::{Path, PathBuf};

use super::{Outcome, TARGETS, target};

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

/// `(target directory name, file)` for every file under `fuzz/<kind>/`.
fn inputs(kind: &str) -> Vec<(String, PathBuf)> {
    let mut out = Vec::new();
    let Ok(targets) = std::fs::read_dir(fuzz_dir().join(kind)) else { return out };
    for dir in targets.flatten().filter(|e| e.path().is_dir()) {
        let name = dir.file_name().to_string_lossy().into_owned();
        let mut files: Vec<PathBuf> =
            std::fs::read_dir(dir.path()).into_iter().flatten().flatten().map(|e| e.path()).collect();
        files.sort();
        out.extend(files.into_iter().filter(|f| f.is_file()).map(|f| (name.clone(), f)));
    }
    out.sort();
    out
}

fn replay(kind: &str) -> Vec<(String, PathBuf, Outcome)> {
    inputs(kind)
        .into_iter()
        .map(|(name, file)| {
            let run = target(&name).unwrap_or_else(|| panic!("{}: no fuzz target {name}", file.display()));
            let bytes = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            let outcome = run(&bytes);
            (name, file, outcome)
        })
        .collect()
}

#[test]
fn every_seed_is_accepted_and_every_target_has_seeds() {
    let replayed = replay("corpus");
    for (_, file, outcome) in &replayed {
        assert_eq!(*outcome, Outcome::Accepted, "{} is refused by its target", file.display());
    }
    for (name, _) in TARGETS {
        assert!(replayed.iter().any(|(n, _, _)| n == name), "fuzz/corpus/{name}/ has no seed");
    }
}

#[test]
fn every_regression_input_returns() {
    for (name, file, outcome) in replay("regressions") {
        eprintln!("{name}: {} -> {outcome:?}", file.display());
    }
}

#[test]
fn short_and_empty_inputs_return() {
    for (name, run) in TARGETS {
        for input in [&b""[..], b"\0", b"\xff\xff\xff\xff\xff\xff\xff\xff", b"\x01\x02\x00\x03\x00"] {
            let _ = (name, run(input));
        }
    }
}
