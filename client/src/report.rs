//! Human-readable reports: ATE tables and progress bars.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use scout_slam::eval::ate::{Alignment, AteResult};

/// Formats an ATE result the way `evo_ape` prints its statistics.
pub fn format_ate(result: &AteResult, alignment: Alignment) -> String {
    let aligned = match alignment {
        Alignment::None => "no alignment",
        Alignment::Se3 => "SE(3) Umeyama alignment",
        Alignment::Sim3 => "Sim(3) Umeyama alignment",
    };
    let mut text =
        format!("APE w.r.t. translation part (m)\n(with {aligned}) over {} matched poses\n\n", result.matched);
    for (name, value) in [
        ("max", result.max_m),
        ("mean", result.mean_m),
        ("median", result.median_m),
        ("min", result.min_m),
        ("rmse", result.rmse_m),
        ("std", result.std_m),
    ] {
        text.push_str(&format!("{name:>10}\t{value:.6}\n"));
    }
    if alignment == Alignment::Sim3 {
        text.push_str(&format!("{:>10}\t{:.6}\n", "scale", result.scale));
    }
    text
}

/// A progress bar over `len` frames (hidden when stderr is not a terminal or `quiet`).
pub fn frame_progress(len: usize, message: &str, quiet: bool) -> ProgressBar {
    let bar = progress(len as u64, "{msg:>12} [{bar:40}] {pos}/{len} frames {per_sec} eta {eta}", quiet);
    bar.set_message(message.to_string());
    bar
}

/// A progress bar over `seconds` of wall time, its message after the count (`scout loadtest`).
pub fn seconds_progress(seconds: u64, quiet: bool) -> ProgressBar {
    progress(seconds, "[{bar:40}] {pos}/{len} s  {msg}", quiet)
}

fn progress(len: u64, template: &str, quiet: bool) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    let style =
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> ");
    bar.set_style(style);
    bar
}
