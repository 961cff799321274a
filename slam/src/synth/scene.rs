//! The room: walls, floor, ceiling, furniture (axis-aligned boxes) and walking people (boxes
//! turning about the vertical), with analytic ray intersection.
//!
//! The world frame has z up, the floor at z = 0 and the room spanning x ∈ [-3, 3], y ∈ [-2.5, 2.5],
//! z ∈ [0, 3] metres. Textures are functions of each object's own coordinates, so a surface
//! looks the same from every view.

use std::ops::{Add, Mul, Sub};

use super::config::CameraMotion;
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

/// A person at one instant: a box of [`PERSON_SIZE`] standing at `(x, y)`, facing `heading`.
#[derive(Debug, Clone, Copy)]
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
}

impl Scene {
    /// The room, furnished; with `dynamic`, the people whose paths cross `motion`'s view.
    pub(crate) fn new(motion: CameraMotion, dynamic: bool) -> Self {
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
        let walkers = if dynamic { walkers_for(motion) } else { Vec::new() };
        Self { boxes, walkers }
    }

    /// The people at time `t_s` (seconds since the first frame).
    pub(crate) fn people_at(&self, t_s: f64) -> Vec<PersonPose> {
        self.walkers.iter().map(|w| w.pose_at(t_s)).collect()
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

#[cfg(test)]
impl Scene {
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
