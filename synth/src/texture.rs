//! Materials: procedural albedo as a function of surface coordinates.
//!
//! A direct photometric tracker needs image gradients nearly everywhere, so every surface carries
//! multi-scale detail (fractal value noise from room scale down to millimetres) on top of
//! structured patterns a real room has: planks, ceiling tiles, wainscot, posters, books, panels,
//! clothes. All of it is pre-filtered by the pixel footprint (see [`super::noise`]).

use super::config::TextureStyle;
use super::noise::{
    band_weight, fbm, interval_coverage, line_coverage, mix, rect_coverage, scale, stripes, value_noise,
};
use super::rng::{hash3, unit_f32};
use super::scene::Hit;

/// What a surface is made of; each variant is a procedural texture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Material {
    /// The room box: walls (each its own colour, wainscot, posters), plank floor, tiled ceiling.
    Room,
    /// Painted or varnished wood; `tone` picks the colour, `panel_m > 0` adds door panels that wide.
    Wood { tone: u32, panel_m: f32 },
    /// A printed cardboard parcel.
    Parcel,
    /// A book shelf (books on the front, wood elsewhere).
    Shelf,
    /// Upholstery.
    Fabric,
    /// A person's clothes, skin and hair; `look` picks the outfit.
    Person { look: u32 },
}

const WOOD_TONES: [[f32; 3]; 5] =
    [[0.62, 0.45, 0.30], [0.80, 0.78, 0.72], [0.45, 0.30, 0.20], [0.30, 0.28, 0.27], [0.55, 0.60, 0.62]];

const BOOK_COLOURS: [[f32; 3]; 8] = [
    [0.65, 0.12, 0.10],
    [0.10, 0.25, 0.55],
    [0.15, 0.45, 0.20],
    [0.85, 0.75, 0.35],
    [0.20, 0.20, 0.22],
    [0.80, 0.80, 0.75],
    [0.55, 0.30, 0.50],
    [0.90, 0.45, 0.15],
];

/// Outfits: shirt, shirt stripe, trousers, skin, hair.
const OUTFITS: [[[f32; 3]; 5]; 4] = [
    [[0.75, 0.20, 0.15], [0.95, 0.85, 0.80], [0.15, 0.18, 0.30], [0.85, 0.65, 0.52], [0.15, 0.10, 0.05]],
    [[0.20, 0.45, 0.70], [0.10, 0.20, 0.40], [0.35, 0.30, 0.25], [0.60, 0.42, 0.30], [0.05, 0.05, 0.05]],
    [[0.30, 0.55, 0.25], [0.90, 0.90, 0.30], [0.12, 0.12, 0.12], [0.90, 0.72, 0.60], [0.55, 0.35, 0.15]],
    [[0.85, 0.80, 0.70], [0.40, 0.20, 0.45], [0.25, 0.35, 0.55], [0.50, 0.35, 0.25], [0.10, 0.08, 0.06]],
];

/// Whether a surface is glossy (varnished or lacquered): the floor, the table top (wood tone 0),
/// the wardrobe (tone 2) and the sideboard (tone 4). Glossy surfaces lose depth at grazing and
/// specular angles when [`super::SynthConfig::depth_holes`] is on; their colour is unaffected.
pub(crate) fn is_glossy(hit: &Hit) -> bool {
    match hit.material {
        Material::Room => hit.axis == 2 && hit.normal.z > 0.0,
        Material::Wood { tone, .. } => matches!(tone, 0 | 2 | 4),
        _ => false,
    }
}

/// Mean colour of a surface of the rich style, for the plain styles' base colours.
fn surface_base(hit: &Hit) -> [f32; 3] {
    match hit.material {
        Material::Room => match hit.axis {
            2 if hit.normal.z > 0.0 => [0.58, 0.40, 0.24],
            2 => [0.86, 0.86, 0.83],
            0 if hit.normal.x > 0.0 => [0.78, 0.74, 0.64],
            0 => [0.62, 0.70, 0.74],
            _ if hit.normal.y > 0.0 => [0.70, 0.76, 0.64],
            _ => [0.80, 0.76, 0.72],
        },
        Material::Wood { tone, .. } => WOOD_TONES[tone as usize % WOOD_TONES.len()],
        Material::Parcel => [0.72, 0.55, 0.36],
        Material::Shelf => [0.55, 0.35, 0.30],
        Material::Fabric => [0.35, 0.25, 0.32],
        Material::Person { .. } => [0.5, 0.5, 0.5],
    }
}

/// [`TextureStyle::Noise`]: the surface's plain colour under strong noise with most of its
/// energy in the finest octaves the pixel resolves (see [`fine_noise`]); a different pattern on
/// every face.
fn noise_surface(hit: &Hit, u: f32, v: f32, fp: f32) -> [f32; 3] {
    let seed = hash3(hit.id, 0x6e6f, 0x6973);
    let n = fine_noise(seed & 0xffff, u, v, fp);
    scale(surface_base(hit), (1.0 + 2.2 * n).max(0.0))
}

/// Zero-mean noise of 7 octaves from 8 to 512 cycles per metre, each 1.3 times as strong as the
/// one below, pre-filtered like [`fbm`] but normalised by the octaves the pixel resolves: the
/// contrast stays about the same at every distance (standard deviation about 0.17) while the
/// grain follows the pixel grid (a few pixels), and it changes smoothly with distance.
fn fine_noise(seed: u32, u: f32, v: f32, fp: f32) -> f32 {
    // cos/sin of 0.6 rad: the per-octave lattice rotation, as in `fbm`.
    const C: f32 = 0.825_335_6;
    const S: f32 = 0.564_642_5;
    const BASE_CYCLES_PER_M: f32 = 8.0;
    let (mut x, mut y) = (u * BASE_CYCLES_PER_M, v * BASE_CYCLES_PER_M);
    let mut cycles_per_pixel = BASE_CYCLES_PER_M * fp;
    let (mut amplitude, mut sum, mut norm2) = (1.0f32, 0.0f32, 0.0f32);
    for k in 0..7u32 {
        let weight = band_weight(cycles_per_pixel);
        if weight <= 0.0 {
            break;
        }
        sum += amplitude * weight * (value_noise(seed.wrapping_add(k.wrapping_mul(0x9e37)), x, y) - 0.5);
        norm2 += (amplitude * weight) * (amplitude * weight);
        amplitude *= 1.3;
        cycles_per_pixel *= 2.0;
        let (nx, ny) = (2.0 * (C * x - S * y) + 17.3, 2.0 * (S * x + C * y) - 9.1);
        x = nx;
        y = ny;
    }
    // At least the coarsest octave's full weight: contrast fades only where even it is filtered.
    2.0 * sum / norm2.sqrt().max(1.0)
}

/// Index of the cell of `size` holding `x`, the nearest other cell, and that cell's share of a
/// pixel footprint `fp` centred at `x` (a box filter across the cell boundary, at most 0.5).
fn cell_share(x: f32, size: f32, fp: f32) -> (i32, i32, f32) {
    let f = x / size;
    let i = f.floor();
    let d = (f - i) * size;
    let w = fp.max(1e-4);
    let i = i as i32;
    if d < 0.5 * size {
        (i, i - 1, (0.5 - d / w).clamp(0.0, 0.5))
    } else {
        (i, i + 1, (0.5 - (size - d) / w).clamp(0.0, 0.5))
    }
}

/// [`TextureStyle::Flat`]: 1 m square patches of the surface's colour at ±20 % brightness,
/// box-filtered at their borders, with 3 % of low-frequency shading as the only detail.
fn flat_surface(hit: &Hit, u: f32, v: f32, fp: f32) -> [f32; 3] {
    const PATCH_M: f32 = 1.0;
    let seed = hash3(hit.id, 0x666c, 0x6174);
    let (iu, ju, wu) = cell_share(u, PATCH_M, fp);
    let (iv, jv, wv) = cell_share(v, PATCH_M, fp);
    let k = |a: i32, b: i32| 0.8 + 0.4 * unit_f32(hash3(a as u32, b as u32, seed));
    let brightness =
        (1.0 - wu) * ((1.0 - wv) * k(iu, iv) + wv * k(iu, jv)) + wu * ((1.0 - wv) * k(ju, iv) + wv * k(ju, jv));
    scale(surface_base(hit), brightness * (1.0 + 0.03 * fbm(seed & 0xffff, u, v, 0.7, 3, 0.5, fp)))
}

/// Surface albedo (linear RGB, about `[0, 1]`) at a hit; `footprint_m` is the pixel's size on
/// the surface. `style` applies to the room and furniture; people always wear their clothes.
pub(crate) fn albedo(hit: &Hit, footprint_m: f32, style: TextureStyle) -> [f32; 3] {
    let p = hit.local;
    let (x, y, z) = (p.x as f32, p.y as f32, p.z as f32);
    // Surface coordinates: the two axes spanning the face; v is height on vertical faces.
    let (u, v) = match hit.axis {
        0 => (y, z),
        1 => (x, z),
        _ => (x, y),
    };
    let fp = footprint_m;
    if !hit.dynamic {
        match style {
            TextureStyle::Rich => {}
            TextureStyle::Noise => return noise_surface(hit, u, v, fp),
            TextureStyle::Flat => return flat_surface(hit, u, v, fp),
        }
    }
    match hit.material {
        Material::Room => match hit.axis {
            2 if hit.normal.z > 0.0 => floor(x, y, fp),
            2 => ceiling(x, y, fp),
            // Walls: one seed and paint colour per wall; the normal says which wall.
            0 if hit.normal.x > 0.0 => wall(1, [0.78, 0.74, 0.64], y, z, fp),
            0 => wall(2, [0.62, 0.70, 0.74], -y, z, fp),
            _ if hit.normal.y > 0.0 => wall(3, [0.70, 0.76, 0.64], x, z, fp),
            _ => wall(4, [0.80, 0.76, 0.72], -x, z, fp),
        },
        Material::Wood { tone, panel_m } => wood(tone, panel_m, hit.axis, u, v, fp),
        Material::Parcel => parcel(u, v, hit.axis as u32, fp),
        Material::Shelf if hit.axis == 1 && hit.normal.y < 0.0 => books(u, v, fp),
        Material::Shelf => wood(0, 0.0, hit.axis, u, v, fp),
        Material::Fabric => fabric(u, v, fp),
        Material::Person { look } => person(look, hit.axis, x, y, z, fp),
    }
}

/// Painted plaster with colour blotches, a wainscot below 0.9 m with a rail and skirting board,
/// and posters of varied design between 1.2 m and 2.3 m.
fn wall(seed: u32, paint: [f32; 3], u: f32, v: f32, fp: f32) -> [f32; 3] {
    let plaster = fbm(seed * 101, u, v, 0.8, 8, 0.66, fp);
    let blotch = fbm(seed * 101 + 50, u, v, 0.3, 3, 0.5, fp);
    let k = 1.0 + 0.35 * plaster;
    let mut c = [paint[0] * (k + 0.12 * blotch), paint[1] * k, paint[2] * (k - 0.12 * blotch)];

    let wainscot = interval_coverage(v, -1.0, 0.9, fp);
    if wainscot > 0.0 {
        let panel = scale(mix(paint, [0.45, 0.35, 0.28], 0.6), 0.9 + 0.3 * fbm(seed * 7 + 3, u, v, 2.0, 6, 0.6, fp));
        let panel = scale(panel, 1.0 - 0.5 * line_coverage(u, 0.45, 0.012, fp));
        c = mix(c, panel, wainscot);
    }
    c = mix(c, [0.92, 0.9, 0.86], interval_coverage(v, 0.88, 0.94, fp));
    c = mix(c, [0.25, 0.2, 0.18], interval_coverage(v, -1.0, 0.1, fp));

    // Posters: one chance per 1.7 m of wall.
    let cell_m = 1.7;
    let cell = (u / cell_m).floor();
    let h = hash3(cell as i32 as u32, seed, 77);
    if unit_f32(h) < 0.7 {
        let u0 = cell * cell_m + 0.2 + 0.3 * unit_f32(h.rotate_left(8));
        let u1 = u0 + 0.55 + 0.5 * unit_f32(h.rotate_left(16));
        let v0 = 1.2 + 0.2 * unit_f32(h.rotate_left(24));
        let v1 = v0 + 0.5 + 0.4 * unit_f32(hash3(h, 1, 2));
        let coverage = rect_coverage(u, v, u0, u1, v0, v1, fp);
        if coverage > 0.0 {
            let frame = rect_coverage(u, v, u0 + 0.03, u1 - 0.03, v0 + 0.03, v1 - 0.03, fp);
            let art = poster(h, u - u0, v - v0, fp);
            let framed = mix([0.08, 0.07, 0.06], art, frame);
            c = mix(c, framed, coverage);
        }
    }
    c
}

/// A poster's picture: abstract colour fields, bold stripes, or a photo-like landscape.
fn poster(h: u32, u: f32, v: f32, fp: f32) -> [f32; 3] {
    let s = h & 0xffff;
    match h % 3 {
        0 => {
            let r = 0.5 + fbm(s, u, v, 3.0, 5, 0.6, fp);
            let g = 0.5 + fbm(s + 1, u, v, 3.0, 5, 0.6, fp);
            let b = 0.5 + fbm(s + 2, u, v, 3.0, 5, 0.6, fp);
            [r * 1.2 - 0.1, g * 1.2 - 0.1, b * 1.2 - 0.1]
        }
        1 => {
            let band = stripes(u + 0.3 * v, 0.12, fp);
            let base = mix([0.9, 0.2, 0.15], [0.95, 0.9, 0.6], band);
            let circle = interval_coverage(((u - 0.3).powi(2) + (v - 0.3).powi(2)).sqrt(), -1.0, 0.18, fp);
            let c = mix(base, [0.1, 0.2, 0.5], circle);
            scale(c, 1.0 + 0.2 * fbm(s, u, v, 10.0, 4, 0.6, fp))
        }
        _ => {
            let horizon = 0.25 + 0.08 * fbm(s, u, 0.0, 2.0, 4, 0.6, fp);
            let sky = mix([0.55, 0.7, 0.9], [0.95, 0.8, 0.6], (v * 1.2).clamp(0.0, 1.0));
            let land = scale([0.25, 0.45, 0.2], 1.0 + 0.8 * fbm(s + 3, u, v, 6.0, 5, 0.65, fp));
            mix(land, sky, interval_coverage(v, horizon, 10.0, fp))
        }
    }
}

/// Wooden planks along x, 16 cm wide, of random lengths and tones, with grain and seams.
fn floor(x: f32, y: f32, fp: f32) -> [f32; 3] {
    let plank_m = 0.16;
    let row = (y / plank_m).floor();
    let row_hash = hash3(row as i32 as u32, 11, 5);
    let length_m = 1.1 + 0.5 * unit_f32(row_hash);
    let along = x + length_m * unit_f32(row_hash.rotate_left(11));
    let board = (along / length_m).floor();
    let tone = 0.75 + 0.5 * unit_f32(hash3(row as i32 as u32, board as i32 as u32, 6));
    // Grain runs along the plank: stretched noise, filtered at its stretched footprint.
    let grain = fbm(row_hash & 0xffff, along * 0.5, y * 6.0, 2.0, 5, 0.6, fp * 6.0);
    let fine = fbm(19, x, y, 6.0, 5, 0.6, fp);
    let k = tone * (1.0 + 0.35 * grain + 0.25 * fine);
    let seam = line_coverage(y, plank_m, 0.006, fp).max(line_coverage(along, length_m, 0.006, fp));
    scale([0.58 * k, 0.40 * k, 0.24 * k], 1.0 - 0.6 * seam)
}

/// Ceiling tiles 0.6 m square with grout lines and speckle.
fn ceiling(x: f32, y: f32, fp: f32) -> [f32; 3] {
    let tile = hash3((x / 0.6).floor() as i32 as u32, (y / 0.6).floor() as i32 as u32, 21);
    let k = (0.93 + 0.1 * unit_f32(tile)) * (1.0 + 0.3 * fbm(23, x, y, 3.0, 6, 0.7, fp));
    let grout = line_coverage(x, 0.6, 0.015, fp).max(line_coverage(y, 0.6, 0.015, fp));
    scale([0.86 * k, 0.86 * k, 0.83 * k], 1.0 - 0.45 * grout)
}

/// Wood with grain along u, optional door panels on vertical faces.
fn wood(tone: u32, panel_m: f32, axis: usize, u: f32, v: f32, fp: f32) -> [f32; 3] {
    let base = WOOD_TONES[tone as usize % WOOD_TONES.len()];
    let grain = fbm(31 + tone, u * 0.6, v * 5.0, 2.0, 5, 0.6, fp * 5.0);
    let fine = fbm(37 + tone, u, v, 4.0, 5, 0.6, fp);
    let blotch = fbm(41 + tone, u, v, 0.8, 2, 0.5, fp);
    let mut c = scale(base, 1.0 + 0.3 * grain + 0.2 * fine + 0.15 * blotch);
    if panel_m > 0.0 && axis != 2 {
        let gap = line_coverage(u, panel_m, 0.008, fp).max(line_coverage(v - 0.05, 0.9, 0.008, fp));
        c = scale(c, 1.0 - 0.6 * gap);
        // A handle near each door edge at 0.8 m.
        let du = u - (u / panel_m).floor() * panel_m;
        let handle = rect_coverage(du, v, panel_m - 0.07, panel_m - 0.05, 0.7, 0.85, fp);
        c = mix(c, [0.75, 0.75, 0.78], handle);
    }
    c
}

/// Cardboard with a printed band and label.
fn parcel(u: f32, v: f32, face: u32, fp: f32) -> [f32; 3] {
    let board = scale([0.72, 0.55, 0.36], 1.0 + 0.3 * fbm(51 + face, u, v, 8.0, 5, 0.6, fp));
    let band = interval_coverage(v, 0.83, 0.88, fp);
    let c = mix(board, [0.15, 0.3, 0.65], band);
    let label = rect_coverage(u.fract().abs(), v, 0.1, 0.2, 0.9, 0.96, fp);
    mix(c, [0.95, 0.95, 0.92], label)
}

/// Rows of books 40 cm high, each 3.5 cm wide with its own colour and height.
fn books(u: f32, v: f32, fp: f32) -> [f32; 3] {
    let row_m = 0.4;
    let row = (v / row_m).floor();
    let in_row = v - row * row_m;
    let book_m = 0.035;
    let index = ((u + 0.013 * row) / book_m).floor();
    let h = hash3(index as i32 as u32, row as i32 as u32, 61);
    let height_m = 0.2 + 0.15 * unit_f32(h);
    let colour = scale(BOOK_COLOURS[(h % 8) as usize], 0.75 + 0.45 * unit_f32(h.rotate_left(9)));
    let colour = scale(colour, 1.0 + 0.2 * fbm(63, u, v, 12.0, 4, 0.6, fp));
    let title = interval_coverage(in_row, 0.03 + 0.55 * height_m, 0.03 + 0.65 * height_m, fp);
    let book = scale(
        mix(colour, [0.9, 0.85, 0.6], 0.7 * title),
        1.0 - 0.7 * line_coverage(u + 0.013 * row, book_m, 0.004, fp),
    );
    let back = [0.12, 0.1, 0.08];
    let c = mix(back, book, interval_coverage(in_row, 0.03, 0.03 + height_m, fp));
    let board = wood(0, 0.0, 1, u, v, fp);
    mix(c, board, interval_coverage(in_row, -1.0, 0.03, fp))
}

/// Woven upholstery: a fine check and some wear.
fn fabric(u: f32, v: f32, fp: f32) -> [f32; 3] {
    let weave = 0.5 * (stripes(u, 0.02, fp) + stripes(v, 0.02, fp));
    let check = stripes(u, 0.15, fp) * stripes(v, 0.15, fp);
    let base = mix([0.25, 0.3, 0.45], [0.45, 0.2, 0.2], check);
    scale(base, 0.85 + 0.3 * weave + 0.3 * fbm(71, u, v, 2.0, 6, 0.6, fp))
}

/// A person: trousers below 0.82 m, a striped shirt, a head from 1.47 m with hair on top and back.
/// Coordinates are the person's own (x right, y forward, z up), so clothes move with them.
fn person(look: u32, axis: usize, x: f32, y: f32, z: f32, fp: f32) -> [f32; 3] {
    let [shirt, stripe, trousers, skin, hair] = OUTFITS[look as usize % OUTFITS.len()];
    let seed = 81 + look * 13;
    let u = if axis == 0 { y } else { x };
    let noise = fbm(seed, u, z, 4.0, 7, 0.6, fp);
    let lower = scale(trousers, 1.0 + 0.4 * noise - 0.3 * line_coverage(u, 0.25, 0.01, fp));
    let period = 0.06 + 0.05 * (look % 3) as f32;
    let upper = scale(mix(shirt, stripe, stripes(z, period, fp)), 1.0 + 0.3 * noise);
    // Hair on top, at the back (local -y) and above 1.62 m; the face is on the front.
    let back_of_head = if axis == 1 && y < 0.0 { 1.0 } else { interval_coverage(z, 1.62, 9.0, fp) };
    let head = mix(scale(skin, 1.0 + 0.15 * noise), scale(hair, 1.0 + 0.5 * noise), back_of_head);
    let belt = interval_coverage(z, 0.80, 0.85, fp);
    let body = mix(mix(lower, upper, interval_coverage(z, 0.82, 9.0, fp)), [0.1, 0.08, 0.06], belt);
    mix(body, head, interval_coverage(z, 1.47, 9.0, fp))
}
