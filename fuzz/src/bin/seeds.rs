//! Writes the seed corpus (`scout_server::fuzz_targets::seeds`) to `fuzz/corpus/<target>/`,
//! replacing files of the same names.

use std::path::Path;
use std::process::ExitCode;

fn main() -> ExitCode {
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    let seeds = match scout_server::fuzz_targets::seeds::all() {
        Ok(seeds) => seeds,
        Err(error) => {
            eprintln!("cannot make the seeds: {error}");
            return ExitCode::FAILURE;
        }
    };
    for seed in seeds {
        let dir = corpus.join(seed.target);
        let path = dir.join(&seed.name);
        if let Err(error) = std::fs::create_dir_all(&dir).and_then(|()| std::fs::write(&path, &seed.bytes)) {
            eprintln!("{}: {error}", path.display());
            return ExitCode::FAILURE;
        }
        println!("{} ({} bytes)", path.display(), seed.bytes.len());
    }
    ExitCode::SUCCESS
}
