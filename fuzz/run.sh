#!/usr/bin/env bash
# Runs every fuzz target (or the ones named) under afl for a bounded time each, one after the
# other, and prints what each found. Not for CI: see README.md.
#
#   fuzz/run.sh [SECONDS_PER_TARGET] [TARGET...]      default: 300 seconds, every target
#
# Seeds come from corpus/<target>/; afl's state goes to out/<target>/ (replaced on each run);
# crashes and hangs are copied to findings/<target>/ (kept across runs).
set -euo pipefail
cd "$(dirname "$0")"

seconds="${1:-300}"
shift || true
if [ "$#" -gt 0 ]; then
    targets=("$@")
else
    targets=()
    for dir in corpus/*/; do targets+=("$(basename "$dir")"); done
fi

command -v cargo-afl >/dev/null || { echo "cargo-afl is missing: cargo install cargo-afl" >&2; exit 1; }
cargo afl build --release --bins

# afl's checks that matter on a workstation, not here: the CPU governor, and crash reports
# that a core_pattern pipe would delay.
export AFL_SKIP_CPUFREQ=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 AFL_NO_UI=1

dictionaries() {
    case "$1" in
        decode_image | frame) echo "-x dict/png.dict -x dict/jpeg.dict" ;;
        config_toml | tenants_toml | manifest) echo "-x dict/toml.dict" ;;
        create_session | session_options | render_request) echo "-x dict/options.dict" ;;
        *) echo "" ;;
    esac
}

summary=()
for target in "${targets[@]}"; do
    [ -d "corpus/$target" ] || { echo "no corpus/$target" >&2; exit 1; }
    rm -rf "out/$target"
    mkdir -p "out/$target" "findings/$target"
    echo "== $target: ${seconds}s"
    # Every crate is instrumented (tonic, wgpu, ...), so the edge map is larger than afl's
    # default: the binary says how large.
    AFL_MAP_SIZE="$(AFL_DUMP_MAP_SIZE=1 "target/release/$target" || true)"
    export AFL_MAP_SIZE
    # -V: stop after the time; -t: a run over 5 s is a hang (1 s times out the first run of a
    # binary this large on a loaded machine); dictionaries where the format has
    # tokens a byte mutator rarely finds.
    # shellcheck disable=SC2046
    cargo afl fuzz -V "$seconds" -t 5000 -i "corpus/$target" -o "out/$target" $(dictionaries "$target") \
        -- "target/release/$target" >"out/$target.log" 2>&1 || echo "afl-fuzz exited with $? (see out/$target.log)"
    stats="out/$target/default/fuzzer_stats"
    found=0
    for kind in crashes hangs; do
        for file in "out/$target/default/$kind"/id*; do
            [ -e "$file" ] || continue
            cp "$file" "findings/$target/$kind-$(basename "$file" | tr ',:' '__')"
            found=$((found + 1))
        done
    done
    if [ -f "$stats" ]; then
        value() { awk -F' *: *' -v key="$1" '$1 == key { print $2 }' "$stats"; }
        summary+=("$(printf '%-16s %6ss %10s execs %6s/s %5s paths %6s edges %8s cov %3s crashes %3s hangs' \
            "$target" "$(value run_time)" "$(value execs_done)" "$(value execs_per_sec)" "$(value corpus_count)" \
            "$(value edges_found)" "$(value bitmap_cvg)" "$(value saved_crashes)" "$(value saved_hangs)")")
    else
        summary+=("$(printf '%-16s no fuzzer_stats (see out/%s.log)' "$target" "$target")")
    fi
done

echo
echo "target           time        execs   rate   paths  edges      cov  crashes hangs"
printf '%s\n' "${summary[@]}"
echo "crashes and hangs copied to fuzz/findings/<target>/ (triage: fuzz/README.md)"
