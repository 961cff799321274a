//! The room: walls, floor, ceiling, furniture (axis-aligned boxes) and walking people (boxes
//! turning about the vertical), with analytic ray intersection.
//!
//! The world frame has z up, the floor at z = 0 and the room spanning x ∈ [-3, 3], y ∈ [-2.5, 2.5],
//! z ∈ [0, 3] metres. Textures are functions of each object's own coordinates, so a surface
//! looks the same from every view.

use std::ops::{Add, Mul, Sub};

use super::config::{CameraMotion, MoverPaths, SynthConfig, TextureStyle};
use super::motion::HOME_EYE;
use super::motion::HOME_TARGET;
use super::texture::Material;

/// A small 3-vector for the render loop (plain fields keep it fast in the opt-level-1 dev build).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct V3 {
    pub(crate) x: f64,
    pub(crate) y: f64,
    pub(crate) z: f64,
}

impl V3 {
    /// A vector from its components.
    pub(crate) const fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }

    /// Dot product.
    #[inline]
    pub(crate) fn dot(self, o: V3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    /// Euclidean length.
    #[inline]
    pub(crate) fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }

    /// Component `axis` (0 = x, 1 = y, 2 = z).
    #[inline]
    pub(crate) fn axis(self, axis: usize) -> f64 {
        match axis {
            0 => self.x,
            1 => self.y,
            _ => self.z,
        }
    }

    /// Component-wise reciprocal (infinite where a component is zero, as the slab test wants).
    #[inline]
    pub(crate) fn recip(self) -> V3 {
        V3::new(1.0 / self.x, 1.0 / self.y, 1.0 / self.z)
    }
}

impl Add for V3 {
    type Output = V3;
    #[inline]
    fn add(self, o: V3) -> V3 {
        V3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl Sub for V3 {
    type Output = V3;
    #[inline]
    fn sub(self, o: V3) -> V3 {
        V3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

impl Mul<f64> for V3 {
    type Output = V3;
    #[inline]
    fn mul(self, k: f64) -> V3 {
        V3::new(self.x * k, self.y * k, self.z * k)
    }
}

/// Hits closer than this along the ray (in units of optical-axis depth) are ignored.
const NEAR: f64 = 1e-3;

/// Lower corner of the room.
pub(crate) const ROOM_MIN: V3 = V3::new(-3.0, -2.5, 0.0);
/// Upper corner of the room.
pub(crate) const ROOM_MAX: V3 = V3::new(3.0, 2.5, 3.0);

/// Person box: width across the walking direction, depth along it, height (metres).
const PERSON_SIZE: V3 = V3::new(0.5, 0.3, 1.7);

/// A ray–surface intersection.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Hit {
    /// Ray parameter; with camera rays of unit z this is the depth along the optical axis.
    pub(crate) t: f64,
    /// Object and face: `object * 8 + face`; edges between ids get supersampled.
    pub(crate) id: u32,
    /// Unit surface normal in world coordinates, facing the ray.
    pub(crate) normal: V3,
    /// World position of the hit.
    pub(crate) point: V3,
    /// Position in the object's own frame (what the texture is a function of).
    pub(crate) local: V3,
    /// Axis of the face normal in the object's own frame (0 = x, 1 = y, 2 = z).
    pub(crate) axis: usize,
    /// The surface material.
    pub(crate) material: Material,
    /// Whether the surface belongs to a moving object.
    pub(crate) dynamic: bool,
}

/// A static axis-aligned box of furniture (or the room itself, seen from inside).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SceneBox {
    min: V3,
    max: V3,
    material: Material,
}

/// A person walking a closed loop on the floor at constant speed.
#[derive(Debug, Clone)]
pub(crate) struct Walker {
    /// Loop corners (x, y) in metres; the loop closes from the last back to the first.
    corners: Vec<(f64, f64)>,
    /// Walking speed, m/s.
    speed_mps: f64,
    /// Arc length along the loop at t = 0, metres.
    start_m: f64,
    material: Material,
}

/// One segment of a [`Script`].
#[derive(Debug, Clone)]
enum Leg {
    /// Walk in a straight line at constant speed, facing the walking direction.
    Walk { from: (f64, f64), to: (f64, f64), duration_s: f64 },
    /// Stand still.
    Stop { at: (f64, f64), heading: (f64, f64), duration_s: f64 },
    /// Turn on the spot from one heading to another through `via` (each step at most 90°),
    /// eased in and out.
    Turn { at: (f64, f64), headings: Vec<(f64, f64)>, duration_s: f64 },
    /// Out of the room (not rendered); the next leg may start anywhere.
    Away { duration_s: f64 },
}

impl Leg {
    fn duration_s(&self) -> f64 {
        match self {
            Leg::Walk { duration_s, .. }
            | Leg::Stop { duration_s, .. }
            | Leg::Turn { duration_s, .. }
            | Leg::Away { duration_s } => *duration_s,
        }
    }
}

/// A person following a looping script of walk / stop / turn / away legs. Only arithmetic and
/// square roots (no trigonometry), so poses are the same bits on every platform.
#[derive(Debug, Clone)]
pub(crate) struct Script {
    legs: Vec<Leg>,
    /// Script time at t = 0, seconds.
    start_s: f64,
    material: Material,
}

/// Builds a [`Script`] leg by leg, keeping track of where the person stands and faces.
struct ScriptBuilder {
    legs: Vec<Leg>,
    at: (f64, f64),
    heading: (f64, f64),
}

fn normalised(v: (f64, f64)) -> (f64, f64) {
    let len = v.0.hypot(v.1);
    if len > 1e-12 { (v.0 / len, v.1 / len) } else { (0.0, 1.0) }
}

impl ScriptBuilder {
    fn new(at: (f64, f64), heading: (f64, f64)) -> Self {
        Self { legs: Vec::new(), at, heading: normalised(heading) }
    }

    /// Walks to `to` at `speed_mps`, first turning (quickly, 0.3 s per 90°) if not facing it.
    fn walk_to(mut self, to: (f64, f64), speed_mps: f64) -> Self {
        let direction = normalised((to.0 - self.at.0, to.1 - self.at.1));
        if direction.0 * self.heading.0 + direction.1 * self.heading.1 < 0.999 {
            self = self.turn_to(direction, 0.3);
        }
        let length = (to.0 - self.at.0).hypot(to.1 - self.at.1);
        self.legs.push(Leg::Walk { from: self.at, to, duration_s: length / speed_mps });
        self.at = to;
        self
    }

    fn stop(mut self, duration_s: f64) -> Self {
        self.legs.push(Leg::Stop { at: self.at, heading: self.heading, duration_s });
        self
    }

    /// Turns to face `heading`, taking `duration_s` per 90° (turns over 90° go through the
    /// perpendicular on the shorter side, or the left for a U-turn).
    fn turn_to(mut self, heading: (f64, f64), duration_s_per_90: f64) -> Self {
        let h = normalised(heading);
        let (h0, dot) = (self.heading, self.heading.0 * h.0 + self.heading.1 * h.1);
        let cross = h0.0 * h.1 - h0.1 * h.0;
        let mut headings = vec![h0];
        let mut steps = 1.0;
        if dot < 0.0 {
            // Through the perpendicular on the side of the turn: left (+90°) unless it goes right.
            let perpendicular = if cross < 0.0 { (h0.1, -h0.0) } else { (-h0.1, h0.0) };
            headings.push(perpendicular);
            steps = 2.0;
        }
        headings.push(h);
        self.legs.push(Leg::Turn { at: self.at, headings, duration_s: duration_s_per_90 * steps });
        self.heading = h;
        self
    }

    fn away(mut self, duration_s: f64) -> Self {
        self.legs.push(Leg::Away { duration_s });
        self
    }

    fn build(self, start_s: f64, material: Material) -> Script {
        Script { legs: self.legs, start_s, material }
    }
}

#[inline]
fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

impl Script {
    fn period_s(&self) -> f64 {
        self.legs.iter().map(Leg::duration_s).sum()
    }

    /// The person at `t_s`, or `None` while away.
    fn pose_at(&self, t_s: f64) -> Option<PersonPose> {
        const STEP_M: f64 = 0.7;
        let period = self.period_s();
        if period <= 0.0 {
            return None;
        }
        let mut t = (self.start_s + t_s).rem_euclid(period);
        let last = self.legs.len().saturating_sub(1);
        for (index, leg) in self.legs.iter().enumerate() {
            let duration = leg.duration_s();
            if t > duration && index < last {
                t -= duration;
                continue;
            }
            let f = if duration > 0.0 { (t / duration).clamp(0.0, 1.0) } else { 1.0 };
            let (at, heading, bob_m) = match leg {
                Leg::Walk { from, to, .. } => {
                    let p = (from.0 + (to.0 - from.0) * f, from.1 + (to.1 - from.1) * f);
                    // A 2 cm bob per step, a parabola per stride (no trigonometry).
                    let walked = (to.0 - from.0).hypot(to.1 - from.1) * f / STEP_M;
                    let phase = walked - walked.floor();
                    (p, normalised((to.0 - from.0, to.1 - from.1)), 0.08 * phase * (1.0 - phase))
                }
                Leg::Stop { at, heading, .. } => (*at, *heading, 0.0),
                Leg::Turn { at, headings, .. } => {
                    let steps = headings.len().saturating_sub(1).max(1);
                    let x = smoothstep(f) * steps as f64;
                    let k = (x.floor() as usize).min(steps - 1);
                    let g = x - k as f64;
                    let (a, b) = (headings[k], headings[(k + 1).min(headings.len() - 1)]);
                    (*at, normalised((a.0 + (b.0 - a.0) * g, a.1 + (b.1 - a.1) * g)), 0.0)
                }
                Leg::Away { .. } => return None,
            };
            return Some(PersonPose { centre: V3::new(at.0, at.1, bob_m), heading, material: self.material });
        }
        None
    }
}

/// A person at one instant: a box of [`PERSON_SIZE`] standing at `(x, y)`, facing `heading`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PersonPose {
    centre: V3,
    /// Unit walking direction (x, y): the box's local +y.
    heading: (f64, f64),
    material: Material,
}

/// Slab test against an axis-aligned box: `(t_near, axis_near, t_far, axis_far)`.
#[inline]
fn slab(origin: V3, inv_dir: V3, min: V3, max: V3) -> (f64, usize, f64, usize) {
    let (mut t_near, mut axis_near, mut t_far, mut axis_far) = (f64::NEG_INFINITY, 0, f64::INFINITY, 0);
    for axis in 0..3 {
        let o = origin.axis(axis);
        let inv = inv_dir.axis(axis);
        let t1 = (min.axis(axis) - o) * inv;
        let t2 = (max.axis(axis) - o) * inv;
        let (t_in, t_out) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
        // NaN (ray parallel and exactly on a slab plane) fails both comparisons and is skipped.
        if t_in > t_near {
            t_near = t_in;
            axis_near = axis;
        }
        if t_out < t_far {
            t_far = t_out;
            axis_far = axis;
        }
    }
    (t_near, axis_near, t_far, axis_far)
}

/// Normal along `axis` facing against the ray direction `dir`.
#[inline]
fn facing_normal(axis: usize, dir: V3) -> V3 {
    let s = if dir.axis(axis) > 0.0 { -1.0 } else { 1.0 };
    match axis {
        0 => V3::new(s, 0.0, 0.0),
        1 => V3::new(0.0, s, 0.0),
        _ => V3::new(0.0, 0.0, s),
    }
}

/// Face index 0..6 from an axis and the ray direction along it.
#[inline]
fn face(axis: usize, dir: V3) -> u32 {
    axis as u32 * 2 + u32::from(dir.axis(axis) > 0.0)
}

/// The whole scene: the room, its furniture and (optionally) the people walking in it.
#[derive(Debug, Clone)]
pub(crate) struct Scene {
    boxes: Vec<SceneBox>,
    walkers: Vec<Walker>,
    scripts: Vec<Script>,
    /// How the room and furniture are textured.
    pub(crate) texture: TextureStyle,
}

impl Scene {
    /// The room of `config`, furnished and textured; with `dynamic`, the people whose paths
    /// cross `motion`'s view.
    pub(crate) fn new(config: &SynthConfig) -> Self {
        let (motion, dynamic) = (config.motion, config.dynamic);
        let b = |min: V3, max: V3, material: Material| SceneBox { min, max, material };
        let boxes = vec![
            b(ROOM_MIN, ROOM_MAX, Material::Room),
            // Table: top and pedestal, a parcel on it.
            b(V3::new(-0.55, 0.9, 0.70), V3::new(0.55, 1.45, 0.76), Material::Wood { tone: 0, panel_m: 0.0 }),
            b(V3::new(-0.12, 1.05, 0.0), V3::new(0.12, 1.3, 0.70), Material::Wood { tone: 3, panel_m: 0.0 }),
            b(V3::new(-0.38, 1.0, 0.76), V3::new(-0.06, 1.3, 1.0), Material::Parcel),
            // Book shelves against the far wall.
            b(V3::new(-2.4, 2.1, 0.0), V3::new(-0.8, 2.5, 2.0), Material::Shelf),
            // Low cabinet and a tall wardrobe along the far wall.
            b(V3::new(0.8, 2.05, 0.0), V3::new(2.0, 2.5, 0.95), Material::Wood { tone: 1, panel_m: 0.4 }),
            b(V3::new(2.3, 1.5, 0.0), V3::new(3.0, 2.5, 2.1), Material::Wood { tone: 2, panel_m: 0.5 }),
            // Sideboard on the right wall, bench on the left wall.
            b(V3::new(2.45, -1.2, 0.0), V3::new(3.0, 0.6, 1.1), Material::Wood { tone: 4, panel_m: 0.6 }),
            b(V3::new(-3.0, -1.8, 0.0), V3::new(-2.5, 0.2, 0.45), Material::Fabric),
        ];
        let (walkers, scripts) = match (dynamic, config.movers) {
            (false, _) => (Vec::new(), Vec::new()),
            (true, MoverPaths::Loops) => (walkers_for(motion), Vec::new()),
            (true, MoverPaths::Approach) => (Vec::new(), approach_scripts()),
        };
        Self { boxes, walkers, scripts, texture: config.texture }
    }

    /// The people at time `t_s` (seconds since the first frame).
    pub(crate) fn people_at(&self, t_s: f64) -> Vec<PersonPose> {
        let walking = self.walkers.iter().map(|w| w.pose_at(t_s));
        walking.chain(self.scripts.iter().filter_map(|s| s.pose_at(t_s))).collect()
    }

    /// Nearest hit of the ray `origin + t·dir` (`t > 0`) with the room or its furniture.
    pub(crate) fn intersect_static(&self, origin: V3, dir: V3, inv_dir: V3) -> Option<Hit> {
        let mut best: Option<(f64, usize, usize)> = None;
        for (index, item) in self.boxes.iter().enumerate() {
            let (t_near, axis_near, t_far, axis_far) = slab(origin, inv_dir, item.min, item.max);
            if t_near > t_far || t_far <= NEAR {
                continue;
            }
            // The room is seen from inside (its far side); furniture from outside, or from inside
            // should the camera ever be in it.
            let (t, axis) = if index == 0 || t_near <= NEAR { (t_far, axis_far) } else { (t_near, axis_near) };
            if best.is_none_or(|(bt, _, _)| t < bt) {
                best = Some((t, axis, index));
            }
        }
        let (t, axis, index) = best?;
        let point = origin + dir * t;
        Some(Hit {
            t,
            id: index as u32 * 8 + face(axis, dir),
            normal: facing_normal(axis, dir),
            point,
            local: point,
            axis,
            material: self.boxes[index].material,
            dynamic: false,
        })
    }
}

/// Nearest hit of the ray with any person; ids start at 1000 so they never equal a static id.
pub(crate) fn intersect_people(people: &[PersonPose], origin: V3, dir: V3) -> Option<Hit> {
    let half_x = 0.5 * PERSON_SIZE.x;
    let half_y = 0.5 * PERSON_SIZE.y;
    let mut best: Option<(f64, usize, usize, V3, V3)> = None;
    for (index, person) in people.iter().enumerate() {
        let (hx, hy) = person.heading;
        // World to person frame: local x = right = (hy, -hx), local y = heading, z up.
        let rel = origin - person.centre;
        let o = V3::new(hy * rel.x - hx * rel.y, hx * rel.x + hy * rel.y, rel.z);
        let d = V3::new(hy * dir.x - hx * dir.y, hx * dir.x + hy * dir.y, dir.z);
        let (t_near, axis_near, t_far, axis_far) =
            slab(o, d.recip(), V3::new(-half_x, -half_y, 0.0), V3::new(half_x, half_y, PERSON_SIZE.z));
        if t_near > t_far || t_far <= NEAR {
            continue;
        }
        let (t, axis) = if t_near <= NEAR { (t_far, axis_far) } else { (t_near, axis_near) };
        if best.is_none_or(|(bt, ..)| t < bt) {
            best = Some((t, axis, index, o, d));
        }
    }
    let (t, axis, index, o, d) = best?;
    let person = &people[index];
    let (hx, hy) = person.heading;
    let n = facing_normal(axis, d);
    // Person frame back to world: the inverse of the rotation above.
    let normal = V3::new(hy * n.x + hx * n.y, -hx * n.x + hy * n.y, n.z);
    Some(Hit {
        t,
        id: 8000 + index as u32 * 8 + face(axis, d),
        normal,
        point: origin + dir * t,
        local: o + d * t,
        axis,
        material: person.material,
        dynamic: true,
    })
}

impl Walker {
    /// Position on the (unsmoothed) loop at arc length `s_m`.
    fn point_at(&self, s_m: f64) -> (f64, f64) {
        let n = self.corners.len();
        let lengths: Vec<f64> = (0..n)
            .map(|i| {
                let (a, b) = (self.corners[i], self.corners[(i + 1) % n]);
                (b.0 - a.0).hypot(b.1 - a.1)
            })
            .collect();
        let total: f64 = lengths.iter().sum();
        if total <= 0.0 {
            return self.corners.first().copied().unwrap_or((0.0, 0.0));
        }
        let mut s = s_m.rem_euclid(total);
        for i in 0..n {
            if s <= lengths[i] || i == n - 1 {
                let (a, b) = (self.corners[i], self.corners[(i + 1) % n]);
                let f = if lengths[i] > 0.0 { (s / lengths[i]).min(1.0) } else { 0.0 };
                return (a.0 + (b.0 - a.0) * f, a.1 + (b.1 - a.1) * f);
            }
            s -= lengths[i];
        }
        self.corners[0]
    }

    /// The person at time `t_s`: corners are rounded off by averaging the loop 0.4 m either side,
    /// which also gives a heading that turns smoothly; a 2 cm bob marks the steps.
    fn pose_at(&self, t_s: f64) -> PersonPose {
        const HALF_WINDOW_M: f64 = 0.4;
        const STEP_M: f64 = 0.7;
        let s = self.start_m + self.speed_mps * t_s;
        let behind = self.point_at(s - HALF_WINDOW_M);
        let ahead = self.point_at(s + HALF_WINDOW_M);
        let (dx, dy) = (ahead.0 - behind.0, ahead.1 - behind.1);
        let len = dx.hypot(dy);
        let heading = if len > 1e-9 { (dx / len, dy / len) } else { (0.0, 1.0) };
        let bob_m = 0.02 * (std::f64::consts::PI * s / STEP_M).sin().abs();
        PersonPose {
            centre: V3::new(0.5 * (behind.0 + ahead.0), 0.5 * (behind.1 + ahead.1), bob_m),
            heading,
            material: self.material,
        }
    }
}

/// The people for each camera path, laid out so they cross that path's view: the camera of
/// `Xyz`, `Rpy` and `Static` stands near (-0.3, -1.3) looking towards the table and far wall;
/// the `Halfsphere` camera circles the table at 1.2 m.
fn walkers_for(motion: CameraMotion) -> Vec<Walker> {
    let person = |corners: Vec<(f64, f64)>, speed_mps: f64, start_m: f64, look: u32| Walker {
        corners,
        speed_mps,
        start_m,
        material: Material::Person { look },
    };
    match motion {
        CameraMotion::Xyz | CameraMotion::Rpy | CameraMotion::Static => vec![
            // Across the room in front of the table, back behind it.
            person(vec![(-2.2, -0.45), (2.1, -0.45), (2.1, 1.78), (-0.3, 1.78), (-2.2, 1.2)], 1.0, 1.0, 0),
            // Towards the camera and away again, on the right of the table.
            person(vec![(0.95, 1.75), (0.95, -0.6), (1.8, -0.9), (1.8, 1.3)], 0.7, 0.5, 1),
        ],
        CameraMotion::Halfsphere => vec![
            // The one passing close: between camera and table about 8 s in, once per 13 s loop.
            person(vec![(-2.6, 0.55), (2.1, 0.55), (2.1, -1.9), (-2.6, -1.9)], 1.1, 8.0, 2),
            // Behind the table, left to right and back.
            person(vec![(-1.6, 1.70), (1.6, 1.70), (1.6, 1.82), (-1.6, 1.82)], 0.8, 0.8, 0),
            // Loops beside the table, left and right.
            person(vec![(-1.1, 0.9), (-1.1, 1.6), (-1.8, 1.6), (-1.8, 0.9)], 0.6, 0.5, 1),
            person(vec![(1.1, 1.6), (1.1, 0.9), (1.8, 0.9), (1.8, 1.6)], 0.7, 1.5, 3),
        ],
    }
}

/// Period of the [`MoverPaths::Approach`] script, seconds.
pub(crate) const APPROACH_PERIOD_S: f64 = 14.0;

/// The [`MoverPaths::Approach`] people, laid out in the home camera's frame on the floor: `a`
/// metres ahead, `c` metres to the right of the `Xyz` / `Rpy` / `Static` camera's home position.
///
/// The first walks in from the left at 1.45 m, stops, turns to face the camera, walks to
/// 1.05 m and stops there (up to about 45 % of the view), turns around, walks away to 2.3 m,
/// turns right and leaves (10.2 s in all); then is away for the rest of the 14 s period. The
/// second mirrors this from the right, half a period later, entering as the first walks away. All numbers are chosen for the `Xyz` camera: its
/// ±0.16 m forward travel keeps the closest person's coverage below 60 %.
fn approach_scripts() -> Vec<Script> {
    let (eye, target) = (HOME_EYE, HOME_TARGET);
    let forward = normalised((target[0] - eye[0], target[1] - eye[1]));
    let right = (forward.1, -forward.0);
    let floor_point = |a: f64, c: f64| (eye[0] + forward.0 * a + right.0 * c, eye[1] + forward.1 * a + right.1 * c);
    let toward_camera = (-forward.0, -forward.1);
    let script = |side: f64, start_s: f64, look: u32| {
        let p = |a: f64, c: f64| floor_point(a, side * c);
        let across = (side * right.0, side * right.1);
        let built = ScriptBuilder::new(p(1.45, -1.9), across)
            .walk_to(p(1.45, -0.05), 1.1)
            .stop(0.8)
            .turn_to(toward_camera, 0.6)
            .walk_to(p(1.05, -0.05), 0.5)
            .stop(1.5)
            .turn_to(forward, 0.5)
            .walk_to(p(2.3, -0.05), 0.9)
            .turn_to(across, 0.5)
            .walk_to(p(2.3, 2.1), 1.1);
        let busy: f64 = built.legs.iter().map(Leg::duration_s).sum();
        built.away((APPROACH_PERIOD_S - busy).max(0.0)).build(start_s, Material::Person { look })
    };
    vec![script(1.0, 0.0, 0), script(-1.0, -0.5 * APPROACH_PERIOD_S, 2)]
}

#[cfg(test)]
impl Scene {
    /// The scripted people's legs at `t_s`: `(person, leg kind)` for each scripted person
    /// present, the kind being "walk", "stop", "turn" or "away".
    pub(crate) fn script_legs_at(&self, t_s: f64) -> Vec<&'static str> {
        self.scripts
            .iter()
            .map(|s| {
                let period = s.period_s();
                let mut t = (s.start_s + t_s).rem_euclid(period);
                for leg in &s.legs {
                    if t <= leg.duration_s() {
                        return match leg {
                            Leg::Walk { .. } => "walk",
                            Leg::Stop { .. } => "stop",
                            Leg::Turn { .. } => "turn",
                            Leg::Away { .. } => "away",
                        };
                    }
                    t -= leg.duration_s();
                }
                "away"
            })
            .collect()
    }

    /// Distance from `point` to the nearest furniture or person at `t_s` (negative inside one),
    /// and to the nearest room wall; for checking that camera paths never pass through things.
    pub(crate) fn clearance_m(&self, point: V3, t_s: f64) -> f64 {
        let box_distance = |p: V3, min: V3, max: V3| {
            let outside = V3::new(
                (min.x - p.x).max(p.x - max.x).max(0.0),
                (min.y - p.y).max(p.y - max.y).max(0.0),
                (min.z - p.z).max(p.z - max.z).max(0.0),
            );
            let inside =
                (min.x - p.x).max(p.x - max.x).max((min.y - p.y).max(p.y - max.y)).max((min.z - p.z).max(p.z - max.z));
            if inside < 0.0 { inside } else { outside.norm() }
        };
        let mut best = f64::INFINITY;
        for item in &self.boxes[1..] {
            best = best.min(box_distance(point, item.min, item.max));
        }
        let room = box_distance(point, ROOM_MIN, ROOM_MAX);
        best = best.min(-room);
        for person in self.people_at(t_s) {
            let (hx, hy) = person.heading;
            let rel = point - person.centre;
            let local = V3::new(hy * rel.x - hx * rel.y, hx * rel.x + hy * rel.y, rel.z);
            let half = V3::new(0.5 * PERSON_SIZE.x, 0.5 * PERSON_SIZE.y, 0.0);
            best =
                best.min(box_distance(local, V3::new(-half.x, -half.y, 0.0), V3::new(half.x, half.y, PERSON_SIZE.z)));
        }
        best
    }
}
