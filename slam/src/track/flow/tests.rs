//! Tests of the classical update operator on analytic value-noise textures with known warps.

use super::*;

/// Test image size (full resolution): a 24×32 grid.
const WIDTH: u32 = 256;
const HEIGHT: u32 = 192;

/// Cells whose true target is this far (px) from the border keep their full pyramid of
/// patches inside the image; nearer ones may be rejected for leaving it.
const INTERIOR_MARGIN: f32 = 24.0;

/// Hash of a lattice point to `[0, 1)` (deterministic, platform-independent).
fn hash(x: i64, y: i64, seed: u64) -> f32 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth (C²) value noise with lattice spacing `spacing` px (x) and `spacing * stretch` (y).
fn value_noise(x: f32, y: f32, spacing: f32, stretch: f32, seed: u64) -> f32 {
    let (gx, gy) = (x / spacing, y / (spacing * stretch));
    let (x0, y0) = (gx.floor(), gy.floor());
    let fade = |t: f32| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let (ax, ay) = (fade(gx - x0), fade(gy - y0));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let top = hash(ix, iy, seed) * (1.0 - ax) + hash(ix + 1, iy, seed) * ax;
    let bottom = hash(ix, iy + 1, seed) * (1.0 - ax) + hash(ix + 1, iy + 1, seed) * ax;
    top * (1.0 - ay) + bottom * ay
}

/// The test texture at a continuous position: two octaves, intensity in `[0.2, 0.6]`.
fn texture(x: f32, y: f32, seed: u64) -> f32 {
    0.2 + 0.4 * (0.6 * value_noise(x, y, 9.0, 1.0, seed) + 0.4 * value_noise(x, y, 4.5, 1.0, seed + 1))
}

fn render(width: u32, height: u32, f: impl Fn(f32, f32) -> f32) -> ImageF32 {
    let data = (0..height).flat_map(|y| (0..width).map(move |x| (x, y))).map(|(x, y)| f(x as f32, y as f32)).collect();
    ImageF32 { width, height, data }
}

/// Deterministic uniform numbers in `[-1, 1)` (xorshift).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
}

/// One edge: the source image, the target image, the true full-resolution map from source to
/// target, and the initial prediction's error (uniform in ±`offset_px` full-res px per axis).
struct Edge {
    source: ImageF32,
    target: ImageF32,
    truth: Box<dyn Fn([f32; 2]) -> [f32; 2]>,
    offset_px: f32,
}

struct Outcome {
    targets: FlowTargets,
    stats: OperatorStats,
    /// Per cell: full-resolution error of the target (NaN where the weight is 0).
    error_px: Vec<f32>,
    /// Per cell: the true target, full resolution.
    truth_px: Vec<[f32; 2]>,
}

impl Outcome {
    fn accepted_fraction(&self) -> f32 {
        self.stats.accepted as f32 / self.stats.cells as f32
    }
    /// Fraction of accepted cells among those whose true target patch (with the coarsest
    /// level's margin) lies inside the image: the others may legitimately leave it.
    fn interior_accepted_fraction(&self, margin: f32) -> f32 {
        let inside = |q: &[f32; 2]| {
            q[0] >= margin && q[1] >= margin && q[0] < WIDTH as f32 - margin && q[1] < HEIGHT as f32 - margin
        };
        let (mut total, mut accepted) = (0, 0);
        for (q, w) in self.truth_px.iter().zip(&self.targets.weight) {
            if inside(q) {
                total += 1;
                accepted += usize::from(w[0] > 0.0);
            }
        }
        accepted as f32 / total as f32
    }
    fn max_error(&self) -> f32 {
        self.error_px.iter().copied().filter(|e| e.is_finite()).fold(0.0, f32::max)
    }
    fn weight(&self, index: usize) -> f32 {
        let [wx, wy] = self.targets.weight[index];
        0.5 * (wx + wy)
    }
}

fn run_edge(edge: &Edge, config: ClassicalOperatorConfig) -> Outcome {
    let (gw, gh) = (edge.source.width / 8, edge.source.height / 8);
    let source = FlowImage::new(&edge.source, config.levels);
    let target = FlowImage::new(&edge.target, config.levels);
    let mut rng = Rng(0x2545_F491_4F6C_DD1D);
    let mut truth_px = Vec::new();
    let mut initial = Vec::new();
    for v in 0..gh {
        for u in 0..gw {
            let q = (edge.truth)([grid_to_full(u as f32), grid_to_full(v as f32)]);
            truth_px.push(q);
            let guess = [q[0] + edge.offset_px * rng.next(), q[1] + edge.offset_px * rng.next()];
            initial.push([full_to_grid(guess[0]), full_to_grid(guess[1])]);
        }
    }
    let mut operator = ClassicalOperator::new(config);
    let targets = operator.update(&source, &target, gw, gh, &initial);
    assert_eq!(targets.target_px.len(), (gw * gh) as usize);
    assert_eq!(targets.weight.len(), (gw * gh) as usize);
    let stats = *operator.stats();
    let s = stats;
    assert_eq!(
        s.accepted + s.no_prediction + s.outside + s.textureless + s.diverged + s.residual + s.forward_backward,
        s.cells
    );
    let error_px = targets
        .target_px
        .iter()
        .zip(&targets.weight)
        .zip(&truth_px)
        .map(|((t, w), q)| {
            assert!(t[0].is_finite() && t[1].is_finite());
            assert!(w[0] >= 0.0 && w[1] >= 0.0 && w[0] <= 1.0 && w[1] <= 1.0, "{w:?}");
            if w[0] > 0.0 || w[1] > 0.0 {
                (grid_to_full(t[0]) - q[0]).hypot(grid_to_full(t[1]) - q[1])
            } else {
                f32::NAN
            }
        })
        .collect();
    println!("{stats:?}");
    Outcome { targets, stats, error_px, truth_px }
}

fn translation_edge(shift: [f32; 2], offset_px: f32) -> Edge {
    Edge {
        source: render(WIDTH, HEIGHT, |x, y| texture(x, y, 7)),
        target: render(WIDTH, HEIGHT, |x, y| texture(x - shift[0], y - shift[1], 7)),
        truth: Box::new(move |p| [p[0] + shift[0], p[1] + shift[1]]),
        offset_px,
    }
}

/// A plane seen from two views: `target(H p) = source(p)` for a small homography `H`.
fn homography_edge(offset_px: f32) -> Edge {
    let (s, c) = (1f32.to_radians().sin(), 1f32.to_radians().cos());
    let h = nalgebra::Matrix3::new(1.02 * c, -s, 3.3, s, 1.02 * c, -2.2, 3e-5, -2e-5, 1.0);
    let h_inv = h.try_inverse().expect("invertible");
    let apply = |m: &nalgebra::Matrix3<f32>, p: [f32; 2]| {
        let q = m * nalgebra::Vector3::new(p[0], p[1], 1.0);
        [q.x / q.z, q.y / q.z]
    };
    Edge {
        source: render(WIDTH, HEIGHT, |x, y| texture(x, y, 11)),
        target: render(WIDTH, HEIGHT, move |x, y| {
            let p = apply(&h_inv, [x, y]);
            texture(p[0], p[1], 11)
        }),
        truth: Box::new(move |p| apply(&h, p)),
        offset_px,
    }
}

#[test]
fn grid_convention_matches_the_scaled_camera() {
    assert_eq!(grid_to_full(0.0), 3.5);
    assert_eq!(grid_to_full(2.0), 19.5);
    assert_eq!(full_to_grid(grid_to_full(5.25)), 5.25);
}

#[test]
fn flow_image_builds_the_requested_levels() {
    let image = FlowImage::new(&render(WIDTH, HEIGHT, |x, y| texture(x, y, 1)), 3);
    assert_eq!((image.width(), image.height(), image.level_count()), (WIDTH, HEIGHT, 3));
    assert_eq!(image.level(2).gray.width, WIDTH / 4);
    // Stops before a level gets smaller than the pyramid minimum, and always has one level.
    assert_eq!(FlowImage::new(&render(20, 20, |_, _| 0.5), 9).level_count(), 2);
    assert_eq!(FlowImage::new(&render(20, 20, |_, _| 0.5), 0).level_count(), 1);
}

#[test]
fn recovers_a_subpixel_translation_from_half_a_grid_cell_off() {
    let outcome = run_edge(&translation_edge([2.37, -1.61], 4.0), ClassicalOperatorConfig::default());
    let max = outcome.max_error();
    println!("max error {max:.4} px, accepted {:.3}", outcome.accepted_fraction());
    assert!(max < 0.05, "max error {max} px");
    assert!(outcome.interior_accepted_fraction(INTERIOR_MARGIN) > 0.98, "{:?}", outcome.stats);
    let mean_weight = (0..outcome.stats.cells).map(|i| outcome.weight(i)).sum::<f32>() / outcome.stats.cells as f32;
    assert!(mean_weight > 0.6, "mean weight {mean_weight}");
}

#[test]
fn coarse_to_fine_recovers_a_translation_from_far_off() {
    // ±8 px per axis (a grid cell) is beyond the finest level's basin on this texture.
    let edge = translation_edge([-5.3, 3.8], 8.0);
    let outcome = run_edge(&edge, ClassicalOperatorConfig::default());
    let single = run_edge(&edge, ClassicalOperatorConfig { levels: 1, ..Default::default() });
    let good = |o: &Outcome| o.error_px.iter().filter(|e| **e < 0.05).count();
    println!("within 0.05 px: {} with 3 levels, {} with 1", good(&outcome), good(&single));
    assert!(good(&outcome) as f32 > 0.8 * outcome.stats.cells as f32, "{:?}", outcome.stats);
    assert!(good(&outcome) as f32 > 1.3 * good(&single) as f32);
    // The few cells that locked onto a wrong match there are not confident about it.
    for (i, e) in outcome.error_px.iter().enumerate() {
        if *e >= 0.05 {
            assert!(outcome.weight(i) < 0.5, "cell {i}: error {e} px, weight {}", outcome.weight(i));
        }
    }
    let wrong = outcome.error_px.iter().filter(|e| **e >= 0.05).count();
    assert!(wrong as f32 <= 0.01 * outcome.stats.cells as f32, "{wrong} wrong matches");
}

#[test]
fn recovers_a_plane_homography() {
    let outcome = run_edge(&homography_edge(4.0), ClassicalOperatorConfig::default());
    let max = outcome.max_error();
    println!("max error {max:.4} px, accepted {:.3}", outcome.accepted_fraction());
    assert!(max < 0.2, "max error {max} px");
    assert!(outcome.interior_accepted_fraction(INTERIOR_MARGIN) > 0.95, "{:?}", outcome.stats);
}

#[test]
fn tolerates_a_brightness_gain_and_offset() {
    let shift = [1.3, 0.6];
    let mut edge = translation_edge(shift, 4.0);
    edge.target.data.iter_mut().for_each(|v| *v = 1.2 * *v + 0.05);
    let outcome = run_edge(&edge, ClassicalOperatorConfig::default());
    let max = outcome.max_error();
    println!("max error {max:.4} px, accepted {:.3}", outcome.accepted_fraction());
    assert!(max < 0.05, "max error {max} px");
    assert!(outcome.interior_accepted_fraction(INTERIOR_MARGIN) > 0.98, "{:?}", outcome.stats);
}

#[test]
fn textureless_cells_get_zero_weight() {
    // A flat square in both images, with texture around it that fades out smoothly over
    // `FADE` px (a step edge would not survive a subpixel shift of the sampled image).
    const FADE: f32 = 8.0;
    let (x0, x1, y0, y1) = (64.0, 160.0, 48.0, 144.0);
    let scene = move |x: f32, y: f32| {
        let outside = (x0 - x).max(x - x1).max(y0 - y).max(y - y1).clamp(0.0, FADE) / FADE;
        let amount = outside * outside * (3.0 - 2.0 * outside);
        0.4 + amount * (texture(x, y, 3) - 0.4)
    };
    let shift = [1.5, -0.5];
    let edge = Edge {
        source: render(WIDTH, HEIGHT, scene),
        target: render(WIDTH, HEIGHT, move |x, y| scene(x - shift[0], y - shift[1])),
        truth: Box::new(move |p| [p[0] + shift[0], p[1] + shift[1]]),
        offset_px: 2.0,
    };
    let config = ClassicalOperatorConfig::default();
    let outcome = run_edge(&edge, config);
    let margin = config.patch_radius as f32;
    let gw = WIDTH / 8;
    let mut inside = 0;
    for (i, w) in outcome.targets.weight.iter().enumerate() {
        let p = [grid_to_full((i as u32 % gw) as f32), grid_to_full((i as u32 / gw) as f32)];
        if p[0] - margin >= x0 && p[0] + margin < x1 && p[1] - margin >= y0 && p[1] + margin < y1 {
            inside += 1;
            assert_eq!(*w, [0.0, 0.0], "cell {i} at {p:?}");
        }
    }
    assert!(inside >= 80, "{inside}");
    assert!(outcome.stats.textureless >= inside, "{:?}", outcome.stats);
    assert!(outcome.max_error() < 0.1, "textured cells still match: {}", outcome.max_error());

    // An entirely flat image has nothing to align.
    let blank = Edge {
        source: render(WIDTH, HEIGHT, |_, _| 0.5),
        target: render(WIDTH, HEIGHT, |_, _| 0.5),
        truth: Box::new(|p| p),
        offset_px: 1.0,
    };
    let outcome = run_edge(&blank, config);
    assert_eq!(outcome.stats.textureless, outcome.stats.cells);
}

#[test]
fn an_occluded_region_gets_low_weight_and_the_rest_stays_high() {
    let shift = [2.2, 1.4];
    // The target block [96, 176) × [64, 128) shows something else.
    let (x0, x1, y0, y1) = (96.0, 176.0, 64.0, 128.0);
    let occluded = move |x: f32, y: f32| x >= x0 && x < x1 && y >= y0 && y < y1;
    let clear = translation_edge(shift, 2.0);
    let edge = Edge {
        source: render(WIDTH, HEIGHT, |x, y| texture(x, y, 7)),
        target: render(WIDTH, HEIGHT, |x, y| {
            if occluded(x, y) { texture(x, y, 1234) } else { texture(x - shift[0], y - shift[1], 7) }
        }),
        truth: Box::new(move |p| [p[0] + shift[0], p[1] + shift[1]]),
        offset_px: 2.0,
    };
    let check = |config: ClassicalOperatorConfig| {
        let reference = run_edge(&clear, config);
        let outcome = run_edge(&edge, config);
        let r = config.patch_radius as f32;
        // The coarsest level's patch and the search range, in full-resolution pixels.
        let reach = r * (1 << (config.levels - 1)) as f32 + edge.offset_px + 2.0;
        let (mut inside, mut inside_low, mut far, mut far_kept) = (0, 0, 0, 0);
        let (mut inside_weight, mut far_weight) = (0.0, 0.0);
        for (i, q) in outcome.truth_px.iter().enumerate() {
            let w = outcome.weight(i);
            if q[0] - r >= x0 && q[0] + r < x1 && q[1] - r >= y0 && q[1] + r < y1 {
                inside += 1;
                inside_low += usize::from(w < 0.1);
                inside_weight += w;
            } else if q[0] + reach < x0 || q[0] - reach >= x1 || q[1] + reach < y0 || q[1] - reach >= y1 {
                far += 1;
                far_kept += usize::from(w >= 0.99 * reference.weight(i));
                far_weight += w;
            }
        }
        let (inside_mean, far_mean) = (inside_weight / inside as f32, far_weight / far as f32);
        println!(
            "occluded {inside_low}/{inside} low (mean {inside_mean:.3}), far {far_kept}/{far} kept (mean {far_mean:.3})"
        );
        // A few occluded cells may find a spurious match in the unrelated texture; on average
        // the occluded region must count for little.
        assert!(inside_mean < 0.15 * far_mean, "{inside_mean} vs {far_mean}");
        (outcome, inside, inside_low, far, far_kept)
    };

    let (outcome, inside, inside_low, far, far_kept) = check(ClassicalOperatorConfig::default());
    assert!(inside >= 40);
    assert!(inside_low as f32 >= 0.9 * inside as f32, "{inside_low}/{inside} {:?}", outcome.stats);
    assert!(far_kept as f32 >= 0.98 * far as f32, "{far_kept}/{far}");

    // With the residual and correlation tests off, forward–backward consistency (and the
    // divergence test) alone still reject most of the occluded cells.
    let fb_only = ClassicalOperatorConfig { max_residual: f32::INFINITY, min_ncc: -1.0, ..Default::default() };
    let (outcome, inside, inside_low, far, far_kept) = check(fb_only);
    assert!(outcome.stats.forward_backward > 0, "{:?}", outcome.stats);
    assert!(inside_low as f32 >= 0.7 * inside as f32, "{inside_low}/{inside}");
    assert!(far_kept as f32 >= 0.98 * far as f32, "{far_kept}/{far}");
}

#[test]
fn no_prediction_means_zero_weight() {
    let edge = translation_edge([1.0, 1.0], 1.0);
    let source = FlowImage::new(&edge.source, 3);
    let target = FlowImage::new(&edge.target, 3);
    let (gw, gh) = (WIDTH / 8, HEIGHT / 8);
    let mut initial: Vec<[f32; 2]> =
        (0..gh).flat_map(|v| (0..gw).map(move |u| [u as f32 + 0.125, v as f32 + 0.125])).collect();
    initial[40] = [f32::NAN, 3.0];
    initial[41] = [2.0, f32::NAN];
    initial[42] = [f32::INFINITY, 1.0];
    let mut operator = ClassicalOperator::new(ClassicalOperatorConfig::default());
    let out = operator.update(&source, &target, gw, gh, &initial);
    for i in 40..43 {
        assert_eq!(out.weight[i], [0.0, 0.0]);
        assert!(out.target_px[i].iter().all(|t| t.is_finite()));
    }
    assert!(out.weight[100][0] > 0.0);
    assert_eq!(operator.stats().no_prediction, 3);

    // A short prediction slice: the missing cells count as NaN.
    let out = operator.update(&source, &target, gw, gh, &initial[..10]);
    assert_eq!(out.weight.len(), (gw * gh) as usize);
    assert!(out.weight[10..].iter().all(|w| *w == [0.0, 0.0]));
    assert_eq!(operator.stats().no_prediction, (gw * gh) as usize - 10);
}

#[test]
fn edge_like_texture_is_confident_across_the_edge_only() {
    // Stretched noise: varies fast along x, slowly along y.
    let shift = [1.2, 0.7];
    let stretched = |x: f32, y: f32| 0.2 + 0.4 * value_noise(x, y, 6.0, 5.0, 21);
    let edge = Edge {
        source: render(WIDTH, HEIGHT, stretched),
        target: render(WIDTH, HEIGHT, move |x, y| stretched(x - shift[0], y - shift[1])),
        truth: Box::new(move |p| [p[0] + shift[0], p[1] + shift[1]]),
        offset_px: 1.0,
    };
    let outcome = run_edge(&edge, ClassicalOperatorConfig::default());
    let (mut sum_x, mut sum_y) = (0.0, 0.0);
    for w in &outcome.targets.weight {
        sum_x += w[0];
        sum_y += w[1];
    }
    println!("mean weight x {} y {}", sum_x / outcome.stats.cells as f32, sum_y / outcome.stats.cells as f32);
    assert!(sum_x > 1.5 * sum_y, "x {sum_x} y {sum_y}");
}

#[test]
#[ignore = "timing; run with --release -- --ignored --nocapture"]
fn timing_one_edge_at_processing_resolution() {
    let (width, height) = (512, 384);
    let shift = [3.3, -2.1];
    let source = render(width, height, |x, y| texture(x, y, 8));
    let target = render(width, height, |x, y| texture(x - shift[0], y - shift[1], 8));
    let config = ClassicalOperatorConfig::default();
    let start = std::time::Instant::now();
    let (source, target) = (FlowImage::new(&source, config.levels), FlowImage::new(&target, config.levels));
    let pyramid_ms = start.elapsed().as_secs_f64() * 1e3 / 2.0;
    let (gw, gh) = (width / 8, height / 8);
    let mut rng = Rng(99);
    let initial: Vec<[f32; 2]> = (0..gh)
        .flat_map(|v| (0..gw).map(move |u| (u, v)))
        .map(|(u, v)| [u as f32 + (shift[0] + 3.0 * rng.next()) / 8.0, v as f32 + (shift[1] + 3.0 * rng.next()) / 8.0])
        .collect();
    let mut operator = ClassicalOperator::new(config);
    let _ = operator.update(&source, &target, gw, gh, &initial);
    let repeats = 20;
    let start = std::time::Instant::now();
    let cpu_start = thread_cpu_ns();
    for _ in 0..repeats {
        std::hint::black_box(operator.update(&source, &target, gw, gh, &initial));
    }
    let ms = start.elapsed().as_secs_f64() * 1e3 / f64::from(repeats);
    // On a shared machine the wall clock includes time the thread waited for a core.
    if let (Some(a), Some(b)) = (cpu_start, thread_cpu_ns()) {
        println!("{:.2} ms CPU per edge", (b - a) as f64 * 1e-6 / f64::from(repeats));
    }
    println!(
        "{gw}x{gh} grid on {width}x{height}: {ms:.2} ms per edge, {pyramid_ms:.2} ms per FlowImage, {:?}",
        operator.stats()
    );
}

/// CPU time this thread has run, ns (Linux `schedstat`), or `None` where unavailable.
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat").ok()?.split_whitespace().next()?.parse().ok()
}

#[test]
fn threads_split_the_grid_without_changing_any_cell() {
    let edge = homography_edge(1.5);
    let one = run_edge(&edge, ClassicalOperatorConfig { threads: 1, ..ClassicalOperatorConfig::default() });
    for threads in [2, 3, 7] {
        let many = run_edge(&edge, ClassicalOperatorConfig { threads, ..ClassicalOperatorConfig::default() });
        assert_eq!(many.targets, one.targets, "{threads} threads");
        assert_eq!(many.stats, one.stats, "{threads} threads");
    }
}
