#![allow(clippy::unwrap_used)] // a panic is the failure report
//! `scout eval` agrees with evo on fixed files: the numbers in `expected.txt` were produced by
//! `evo_ape tum GT EST -a [-s]` (see bench/evo_reference.py).

use std::path::PathBuf;
use std::process::Command;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../slam/tests/data/evo")
}

/// evo's RMSE for (case, mode) from expected.txt.
fn evo_rmse(case: &str, mode: &str) -> f64 {
    let text = std::fs::read_to_string(fixtures().join("expected.txt")).unwrap();
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().collect::<Vec<_>>())
        .find(|f| f.len() >= 4 && f[0] == case && f[1] == mode)
        .map(|f| f[3].parse().unwrap())
        .unwrap_or_else(|| panic!("no evo result for {case} {mode}"))
}

fn scout_eval(case: &str, sim3: bool) -> f64 {
    let mut command = Command::new(env!("CARGO_BIN_EXE_scout"));
    command
        .arg("eval")
        .arg("--gt")
        .arg(fixtures().join("gt.txt"))
        .arg("--est")
        .arg(fixtures().join(format!("{case}.txt")));
    if sim3 {
        command.arg("--sim3");
    }
    let output = command.output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let stdout = String::from_utf8(output.stdout).unwrap();
    stdout
        .lines()
        .find_map(|l| l.trim().strip_prefix("rmse").map(|v| v.trim().parse::<f64>().unwrap()))
        .unwrap_or_else(|| panic!("no rmse line in {stdout}"))
}

#[test]
fn scout_eval_matches_evo_ape_to_a_micrometre() {
    for case in ["est_rigid", "est_scaled", "est_short"] {
        for (sim3, mode) in [(false, "se3"), (true, "sim3")] {
            let ours = scout_eval(case, sim3);
            let evo = evo_rmse(case, mode);
            // The table prints 6 decimals: agreement to its last digit (the requirement is 1e-4 m).
            assert!((ours - evo).abs() < 1e-6, "{case} {mode}: scout {ours} vs evo {evo}");
        }
    }
}

#[test]
fn scout_eval_reports_a_missing_file_clearly() {
    let output = Command::new(env!("CARGO_BIN_EXE_scout"))
        .args(["eval", "--gt", "/nonexistent/gt.txt", "--est", "/nonexistent/est.txt"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("/nonexistent/gt.txt"), "{stderr}");
}
