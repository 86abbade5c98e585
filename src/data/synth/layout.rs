//! Seeded scene layouts: a ring corridor around a central block, and a furnished room,
//! each with a trajectory that keeps the camera in free space.

use std::f64::consts::TAU;

use nalgebra::{Vector2, Vector3};

use super::scene::{FloorStyle, Material, Object, Poster, Scene};
use super::texture::{Rgb, hsv};
use super::trajectory::{Path, Trajectory};
use crate::data::rng::SplitMix64;

/// Smallest horizontal distance kept between the camera path and any object, metres.
const CLEARANCE_M: f64 = 0.75;

fn wall_material(rng: &mut SplitMix64) -> Material {
    let h = rng.next_f64();
    Material::Wall {
        base: hsv(h, rng.uniform(0.1, 0.4), rng.uniform(0.65, 0.9)),
        band: hsv(h + rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.6), rng.uniform(0.35, 0.6)),
        band_top_m: rng.uniform(0.7, 1.1),
        pattern: rng.below(3) as u8,
        seed: rng.next_u64(),
    }
}

fn floor_material(rng: &mut SplitMix64) -> Material {
    let style = [FloorStyle::Tiles, FloorStyle::Planks, FloorStyle::Carpet][rng.below(3)];
    let h = rng.next_f64();
    let (a, b) = match style {
        FloorStyle::Tiles => {
            (hsv(h, rng.uniform(0.0, 0.3), rng.uniform(0.6, 0.85)), hsv(h + 0.5, rng.uniform(0.1, 0.4), rng.uniform(0.25, 0.45)))
        }
        FloorStyle::Planks => (hsv(rng.uniform(0.05, 0.1), 0.55, 0.55), hsv(rng.uniform(0.05, 0.1), 0.7, 0.3)),
        FloorStyle::Carpet => (hsv(h, rng.uniform(0.3, 0.6), 0.45), hsv(h + 0.1, rng.uniform(0.3, 0.6), 0.25)),
    };
    Material::Floor { style, a, b, tile_m: rng.uniform(0.4, 0.6), seed: rng.next_u64() }
}

fn ceiling_material(rng: &mut SplitMix64) -> Material {
    Material::Ceiling { a: hsv(rng.next_f64(), 0.05, rng.uniform(0.8, 0.92)), panel_m: rng.uniform(0.55, 0.65), seed: rng.next_u64() }
}

fn furniture_material(rng: &mut SplitMix64) -> Material {
    let h = rng.next_f64();
    let a: Rgb = hsv(h, rng.uniform(0.2, 0.8), rng.uniform(0.4, 0.85));
    let b: Rgb = hsv(h + rng.uniform(0.1, 0.5), rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.6));
    Material::Furniture { a, b, pattern: rng.below(3) as u8, period_m: rng.uniform(0.08, 0.25), seed: rng.next_u64() }
}

fn concrete(rng: &mut SplitMix64) -> Material {
    Material::Concrete { a: hsv(rng.next_f64(), 0.05, rng.uniform(0.5, 0.7)), seed: rng.next_u64() }
}

/// A vertical wall face of a scene: normal `sign * e_axis`, in the plane `x_axis = plane`,
/// usable along the other horizontal axis over `u`.
#[derive(Debug, Clone)]
struct Wall {
    axis: usize,
    sign: f64,
    plane: f64,
    u: (f64, f64),
    used: Vec<(f64, f64)>,
}

impl Wall {
    fn new(axis: usize, sign: f64, plane: f64, u: (f64, f64)) -> Self {
        Self { axis, sign, plane, u, used: Vec::new() }
    }

    /// Reserves `[u0, u0 + width]` when it is free and inside the wall.
    fn reserve(&mut self, u0: f64, width: f64) -> bool {
        let (a, b) = (u0, u0 + width);
        if a < self.u.0 || b > self.u.1 || self.used.iter().any(|&(c, d)| a < d + 0.1 && c < b + 0.1) {
            return false;
        }
        self.used.push((a, b));
        true
    }

    /// A box against this wall spanning `u` and `z`, protruding `depth` into the space.
    fn box_against(&self, u: (f64, f64), z: (f64, f64), depth: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (n0, n1) = if self.sign > 0.0 { (self.plane, self.plane + depth) } else { (self.plane - depth, self.plane) };
        let mut min = Vector3::new(0.0, 0.0, z.0);
        let mut max = Vector3::new(0.0, 0.0, z.1);
        min[self.axis] = n0;
        max[self.axis] = n1;
        min[1 - self.axis] = u.0;
        max[1 - self.axis] = u.1;
        (min, max)
    }

    fn poster(&self, u: (f64, f64), z: (f64, f64), seed: u64) -> Poster {
        Poster { axis: self.axis, sign: self.sign, plane: self.plane, u, z, seed }
    }
}

fn add_door(objects: &mut Vec<Object>, wall: &mut Wall, rng: &mut SplitMix64, wood: Rgb) -> bool {
    let width = rng.uniform(0.85, 1.0);
    let u0 = rng.uniform(wall.u.0, (wall.u.1 - width).max(wall.u.0));
    if !wall.reserve(u0, width) {
        return false;
    }
    let (min, max) = wall.box_against((u0, u0 + width), (0.0, 2.05), 0.04);
    let door = Material::Door { wood, origin_u: u0, width_m: width, seed: rng.next_u64() };
    objects.push(Object { min, max, shell: false, sides: door.clone(), up: door.clone(), down: door });
    true
}

fn add_posters(posters: &mut Vec<Poster>, walls: &mut [Wall], rng: &mut SplitMix64, count: usize) {
    let mut placed = 0;
    for _ in 0..count * 20 {
        if placed == count {
            break;
        }
        let k = rng.below(walls.len());
        let wall = &mut walls[k];
        let width = rng.uniform(0.5, 1.1);
        let height = rng.uniform(0.5, 0.9);
        let u0 = rng.uniform(wall.u.0, (wall.u.1 - width).max(wall.u.0));
        if wall.reserve(u0, width) {
            let z0 = rng.uniform(1.1, 1.5);
            posters.push(wall.poster((u0, u0 + width), (z0, z0 + height), rng.next_u64()));
            placed += 1;
        }
    }
}

/// Walker (eye height, gait bob) or robot (low, smooth) camera parameters.
fn camera_style(rng: &mut SplitMix64, path: Path, walk_speed: f64, yaw_amp: f64, yaw_bias: f64) -> Trajectory {
    let walker = rng.next_f64() < 0.5;
    let phases: [f64; 7] = std::array::from_fn(|_| rng.uniform(0.0, TAU));
    let s0 = rng.uniform(0.0, path.length());
    let direction = if rng.next_f64() < 0.5 { 1.0 } else { -1.0 };
    if walker {
        Trajectory {
            path,
            s0,
            direction,
            speed: walk_speed * rng.uniform(0.9, 1.2),
            height: rng.uniform(1.45, 1.65),
            bob: (rng.uniform(0.01, 0.025), rng.uniform(1.7, 2.0)),
            sway: rng.uniform(0.02, 0.06),
            yaw: (yaw_amp, yaw_bias),
            pitch: (rng.uniform(-0.12, -0.02), 0.03),
            roll: rng.uniform(0.01, 0.03),
            phases,
        }
    } else {
        Trajectory {
            path,
            s0,
            direction,
            speed: walk_speed * rng.uniform(0.55, 0.75),
            height: rng.uniform(0.8, 1.2),
            bob: (0.003, 1.3),
            sway: rng.uniform(0.0, 0.03),
            yaw: (yaw_amp * 0.7, yaw_bias),
            pitch: (rng.uniform(-0.05, 0.03), 0.012),
            roll: 0.006,
            phases,
        }
    }
}

fn point_rect_distance(p: &Vector2<f64>, min: &Vector3<f64>, max: &Vector3<f64>) -> f64 {
    let dx = (min.x - p.x).max(0.0).max(p.x - max.x);
    let dy = (min.y - p.y).max(0.0).max(p.y - max.y);
    (dx * dx + dy * dy).sqrt()
}

/// A ring corridor: an outer shell around a solid central block, with doors,
/// pilasters, cabinets and posters; the camera walks the ring and turns at its corners.
pub(crate) fn corridor(rng: &mut SplitMix64) -> (Scene, Trajectory) {
    let (lx, ly) = (rng.uniform(9.5, 11.0), rng.uniform(6.5, 8.0));
    let w = rng.uniform(1.9, 2.4);
    let hc = rng.uniform(2.5, 2.9);
    let wall = wall_material(rng);
    let inner_wall = if rng.next_f64() < 0.5 { wall.clone() } else { wall_material(rng) };
    let mut objects = vec![
        Object {
            min: Vector3::zeros(),
            max: Vector3::new(lx, ly, hc),
            shell: true,
            sides: wall,
            up: floor_material(rng),
            down: ceiling_material(rng),
        },
        Object {
            min: Vector3::new(w, w, 0.0),
            max: Vector3::new(lx - w, ly - w, hc),
            shell: false,
            sides: inner_wall,
            up: concrete(rng),
            down: concrete(rng),
        },
    ];
    // Usable wall stretches: the straight parts, away from the corners.
    let m = 0.3;
    let mut outer = vec![
        Wall::new(1, 1.0, 0.0, (w + m, lx - w - m)),
        Wall::new(1, -1.0, ly, (w + m, lx - w - m)),
        Wall::new(0, 1.0, 0.0, (w + m, ly - w - m)),
        Wall::new(0, -1.0, lx, (w + m, ly - w - m)),
    ];
    let mut inner = vec![
        Wall::new(1, -1.0, w, (w + m, lx - w - m)),
        Wall::new(1, 1.0, ly - w, (w + m, lx - w - m)),
        Wall::new(0, -1.0, w, (w + m, ly - w - m)),
        Wall::new(0, 1.0, lx - w, (w + m, ly - w - m)),
    ];
    let wood = hsv(rng.uniform(0.04, 0.12), rng.uniform(0.4, 0.7), rng.uniform(0.35, 0.65));
    for _ in 0..rng.uniform(5.0, 9.0) as usize {
        let k = rng.below(8);
        let wall = if k < 4 { &mut outer[k] } else { &mut inner[k - 4] };
        add_door(&mut objects, wall, rng, wood);
    }
    // Pilasters at a regular spacing on the outer walls.
    let pillar = concrete(rng);
    let spacing = rng.uniform(2.2, 3.2);
    for wall in outer.iter_mut() {
        let mut u = wall.u.0 + rng.uniform(0.0, spacing);
        while u + 0.3 < wall.u.1 {
            if wall.reserve(u, 0.3) {
                let (min, max) = wall.box_against((u, u + 0.3), (0.0, hc), rng.uniform(0.12, 0.2));
                objects.push(Object { min, max, shell: false, sides: pillar.clone(), up: pillar.clone(), down: pillar.clone() });
            }
            u += spacing;
        }
    }
    // Cabinets and benches against the outer walls.
    let max_depth = (w / 2.0 - CLEARANCE_M + 0.2).clamp(0.2, 0.45);
    for _ in 0..rng.uniform(3.0, 7.0) as usize {
        let k = rng.below(4);
        let length = rng.uniform(0.6, 1.6);
        let u0 = rng.uniform(outer[k].u.0, outer[k].u.1 - length);
        if outer[k].reserve(u0, length) {
            let (min, max) = outer[k].box_against((u0, u0 + length), (0.0, rng.uniform(0.45, 1.9)), rng.uniform(0.25, max_depth));
            let mat = furniture_material(rng);
            objects.push(Object { min, max, shell: false, sides: mat.clone(), up: mat.clone(), down: mat });
        }
    }
    let mut posters = Vec::new();
    let mut walls: Vec<Wall> = outer.into_iter().chain(inner).collect();
    let n_posters = rng.uniform(6.0, 12.0) as usize;
    add_posters(&mut posters, &mut walls, rng, n_posters);
    let path = Path::RoundedRect { x0: w / 2.0, y0: w / 2.0, x1: lx - w / 2.0, y1: ly - w / 2.0, r: 0.8 };
    let len = path.length();
    let n_lights = (len / 2.5).round() as usize;
    let lights = (0..n_lights)
        .map(|k| {
            let (p, _) = path.at(len * k as f64 / n_lights as f64);
            Vector3::new(p.x, p.y, hc - 0.3)
        })
        .collect();
    let trajectory = camera_style(rng, path, 1.1, 0.1, 0.0);
    let light_dir = Vector3::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0).normalize();
    (Scene { objects, posters, lights, light_dir }, trajectory)
}

/// A furnished room: shell, wall cabinets and shelves, tables, pillars, crates, doors
/// and posters, all kept clear of an elliptical camera loop that looks inwards.
pub(crate) fn room(rng: &mut SplitMix64) -> (Scene, Trajectory) {
    let (lx, ly) = (rng.uniform(6.0, 8.0), rng.uniform(5.0, 6.5));
    let hc = rng.uniform(2.6, 3.0);
    let mut objects = vec![Object {
        min: Vector3::zeros(),
        max: Vector3::new(lx, ly, hc),
        shell: true,
        sides: wall_material(rng),
        up: floor_material(rng),
        down: ceiling_material(rng),
    }];
    let path =
        Path::Ellipse { cx: lx / 2.0, cy: ly / 2.0, a: lx / 2.0 - 1.5, b: ly / 2.0 - 1.5, wobble: 0.06, phase: rng.uniform(0.0, TAU) };
    let trajectory = camera_style(rng, path.clone(), 0.75, 0.15, 0.45);
    let samples: Vec<Vector2<f64>> = (0..400).map(|k| path.at(path.length() * k as f64 / 400.0).0).collect();
    let reach = trajectory.sway + 0.02;
    let clear = |min: &Vector3<f64>, max: &Vector3<f64>| samples.iter().all(|p| point_rect_distance(p, min, max) >= CLEARANCE_M + reach);
    let overlaps = |objects: &[Object], min: &Vector3<f64>, max: &Vector3<f64>| {
        objects[1..].iter().any(|o| {
            min.x < o.max.x + 0.05
                && o.min.x < max.x + 0.05
                && min.y < o.max.y + 0.05
                && o.min.y < max.y + 0.05
                && min.z < o.max.z
                && o.min.z < max.z
        })
    };
    let mut walls = vec![
        Wall::new(1, 1.0, 0.0, (0.2, lx - 0.2)),
        Wall::new(1, -1.0, ly, (0.2, lx - 0.2)),
        Wall::new(0, 1.0, 0.0, (0.2, ly - 0.2)),
        Wall::new(0, -1.0, lx, (0.2, ly - 0.2)),
    ];
    let wood = hsv(rng.uniform(0.04, 0.12), rng.uniform(0.4, 0.7), rng.uniform(0.35, 0.65));
    for _ in 0..1 + rng.below(2) {
        let k = rng.below(4);
        add_door(&mut objects, &mut walls[k], rng, wood);
    }
    let mut placed = 0;
    for _ in 0..300 {
        if placed >= 12 {
            break;
        }
        let kind = rng.below(4);
        let (min, max, mat) = match kind {
            0 => {
                // Cabinet or shelf against a wall.
                let k = rng.below(4);
                let width = rng.uniform(0.6, 1.8);
                let u0 = rng.uniform(walls[k].u.0, walls[k].u.1 - width);
                let (min, max) = walls[k].box_against((u0, u0 + width), (0.0, rng.uniform(0.5, 2.0)), rng.uniform(0.35, 0.6));
                if !clear(&min, &max) || overlaps(&objects, &min, &max) || !walls[k].reserve(u0, width) {
                    continue;
                }
                (min, max, furniture_material(rng))
            }
            1 => {
                // Table near the middle, sometimes with a box on it.
                let (sx, sy) = (rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0));
                let c = Vector2::new(lx / 2.0 + rng.uniform(-0.8, 0.8), ly / 2.0 + rng.uniform(-0.5, 0.5));
                let min = Vector3::new(c.x - sx / 2.0, c.y - sy / 2.0, 0.0);
                let max = Vector3::new(c.x + sx / 2.0, c.y + sy / 2.0, rng.uniform(0.7, 0.8));
                if !clear(&min, &max) || overlaps(&objects, &min, &max) {
                    continue;
                }
                if rng.next_f64() < 0.6 {
                    let top = Vector3::new(c.x - 0.2, c.y - 0.1, max.z);
                    let mat = furniture_material(rng);
                    objects.push(Object {
                        min: top,
                        max: Vector3::new(c.x + 0.2, c.y + 0.1, max.z + 0.3),
                        shell: false,
                        sides: mat.clone(),
                        up: mat.clone(),
                        down: mat,
                    });
                }
                (min, max, furniture_material(rng))
            }
            2 => {
                // Pillar, floor to ceiling.
                let s = rng.uniform(0.3, 0.45);
                let c = Vector2::new(rng.uniform(0.5, lx - 0.5), rng.uniform(0.5, ly - 0.5));
                let min = Vector3::new(c.x - s / 2.0, c.y - s / 2.0, 0.0);
                let max = Vector3::new(c.x + s / 2.0, c.y + s / 2.0, hc);
                if !clear(&min, &max) || overlaps(&objects, &min, &max) {
                    continue;
                }
                (min, max, concrete(rng))
            }
            _ => {
                // Crate or chair-like box anywhere clear.
                let s = rng.uniform(0.35, 0.6);
                let c = Vector2::new(rng.uniform(0.4, lx - 0.4), rng.uniform(0.4, ly - 0.4));
                let min = Vector3::new(c.x - s / 2.0, c.y - s / 2.0, 0.0);
                let max = Vector3::new(c.x + s / 2.0, c.y + s / 2.0, rng.uniform(0.4, 0.9));
                if !clear(&min, &max) || overlaps(&objects, &min, &max) {
                    continue;
                }
                (min, max, furniture_material(rng))
            }
        };
        objects.push(Object { min, max, shell: false, sides: mat.clone(), up: mat.clone(), down: mat });
        placed += 1;
    }
    let mut posters = Vec::new();
    let n_posters = rng.uniform(4.0, 8.0) as usize;
    add_posters(&mut posters, &mut walls, rng, n_posters);
    let lights = vec![
        Vector3::new(lx * 0.3, ly * 0.35, hc - 0.3),
        Vector3::new(lx * 0.7, ly * 0.65, hc - 0.3),
        Vector3::new(lx * rng.uniform(0.2, 0.8), ly * rng.uniform(0.2, 0.8), hc - 0.3),
    ];
    let light_dir = Vector3::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0).normalize();
    (Scene { objects, posters, lights, light_dir }, trajectory)
}
