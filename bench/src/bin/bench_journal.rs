//! The cost of `checkpoints.fsync = "frame"`: appends journal records (the per-frame durability
//! record a checkpointing session writes before each update) with each policy into a folder on
//! the disk under test, and prints the time per record and the ratio to the default.
//!
//! `cargo run --release -p scout-bench --bin bench_journal -- [--records N] [--dir DIR]`
//! (DIR must be on a real disk: a tmpfs makes every flush free.)

use std::time::Instant;

use clap::Parser;
use nalgebra::Isometry3;
use scout_server::checkpoint::CheckpointStore;
use scout_server::config::FsyncPolicy;
use scout_slam::pipeline::FrameResult;

/// Journal appends with and without a disk flush per record.
#[derive(Parser)]
struct Args {
    /// Records per policy.
    #[arg(long, default_value_t = 500)]
    records: u64,
    /// Where the journals are written (a temporary folder inside it, removed afterwards).
    #[arg(long, default_value = "target")]
    dir: std::path::PathBuf,
}

fn per_record_us(args: &Args, fsync: FsyncPolicy) -> anyhow::Result<f64> {
    std::fs::create_dir_all(&args.dir)?;
    let root = tempfile::tempdir_in(&args.dir)?;
    let store = CheckpointStore::open(root.path(), 1, fsync)?;
    let mut disk = store.writer("bench");
    let started = Instant::now();
    for sequence in 0..args.records {
        let result = FrameResult::pose_only(sequence, sequence as f64 / 30.0, Isometry3::identity(), false, 0);
        disk.journal(&result)?;
    }
    Ok(started.elapsed().as_secs_f64() * 1e6 / args.records as f64)
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let checkpoint = per_record_us(&args, FsyncPolicy::Checkpoint)?;
    let frame = per_record_us(&args, FsyncPolicy::Frame)?;
    println!("journal append, {} records in {}:", args.records, args.dir.display());
    println!("  fsync = \"checkpoint\" (default): {checkpoint:>9.1} us per record");
    println!("  fsync = \"frame\":                {frame:>9.1} us per record ({:.1}x)", frame / checkpoint);
    Ok(())
}
