//! Scene description (axis-aligned boxes and decals), ray casting and Lambertian shading.
//!
//! World frame: x and y horizontal, z up, metres; the floor is z = 0.

use nalgebra::Vector3;

use super::texture::{Rgb, checker, fbm, grid_line, hash3, hsv, mix, noise, scale, smooth_step};

/// How a floor is patterned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum FloorStyle {
    /// Square tiles with grout lines, alternating colours (a checker).
    Tiles,
    /// Wooden planks with staggered joints.
    Planks,
    /// Mottled carpet.
    Carpet,
}

/// Surface materials; all textures are functions of world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Material {
    /// A floor.
    Floor { style: FloorStyle, a: Rgb, b: Rgb, tile_m: f64, seed: u64 },
    /// A suspended ceiling of square panels, some of them light panels.
    Ceiling { a: Rgb, panel_m: f64, seed: u64 },
    /// Painted wall with a lower band (wainscot) and a skirting board; `pattern` 0 plain
    /// (mottled), 1 striped wallpaper, 2 diamond wallpaper.
    Wall { base: Rgb, band: Rgb, band_top_m: f64, pattern: u8, seed: u64 },
    /// A wooden door; `origin` is the door's lower-left corner (u, z) on its wall.
    Door { wood: Rgb, origin_u: f64, width_m: f64, seed: u64 },
    /// Concrete (pillars, pilasters).
    Concrete { a: Rgb, seed: u64 },
    /// Furniture: `pattern` 0 stripes, 1 checker, 2 blotches.
    Furniture { a: Rgb, b: Rgb, pattern: u8, period_m: f64, seed: u64 },
}

/// An axis-aligned box. A shell is seen from inside (the room), a solid from outside.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Object {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
    pub shell: bool,
    /// Material of the vertical faces.
    pub sides: Material,
    /// Material of the face whose normal points up (a shell's floor, a box's top).
    pub up: Material,
    /// Material of the face whose normal points down (a shell's ceiling).
    pub down: Material,
}

/// A poster: a textured rectangle on a vertical face with normal `sign * e_axis`,
/// lying in the plane `x_axis = plane`, spanning `u` horizontally and `z` vertically.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Poster {
    pub axis: usize,
    pub sign: f64,
    pub plane: f64,
    pub u: (f64, f64),
    pub z: (f64, f64),
    pub seed: u64,
}

/// A whole scene with its (view-independent) lighting.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Scene {
    pub objects: Vec<Object>,
    pub posters: Vec<Poster>,
    /// Point lights (positions, metres).
    pub lights: Vec<Vector3<f64>>,
    /// Direction *towards* the distant light, unit.
    pub light_dir: Vector3<f64>,
}

/// A ray's first intersection.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Hit {
    /// Ray parameter: the point is `origin + t * dir`.
    pub t: f64,
    pub object: usize,
    /// Axis of the surface normal (0 x, 1 y, 2 z) and its sign.
    pub axis: usize,
    pub sign: f64,
}

/// Ambient, distant-light and point-light weights of the shading.
const AMBIENT: f32 = 0.42;
const DIRECTIONAL: f32 = 0.28;
const POINT: f32 = 0.55;

impl Scene {
    /// The nearest intersection of the ray `origin + t dir`, t > 0.
    pub fn cast(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let inv = Vector3::new(1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z);
        for (k, obj) in self.objects.iter().enumerate() {
            let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
            let mut lo = [0.0; 3];
            let mut hi = [0.0; 3];
            for a in 0..3 {
                let t0 = (obj.min[a] - origin[a]) * inv[a];
                let t1 = (obj.max[a] - origin[a]) * inv[a];
                lo[a] = t0.min(t1);
                hi[a] = t0.max(t1);
                t_near = t_near.max(lo[a]);
                t_far = t_far.min(hi[a]);
            }
            if t_near > t_far {
                continue;
            }
            let t = if obj.shell { t_far } else { t_near };
            if t <= 1e-9 || best.is_some_and(|b| t >= b.t) {
                continue;
            }
            // The face hit: the axis whose slab bound equals t.
            let bounds = if obj.shell { &hi } else { &lo };
            let axis = (0..3).find(|&a| bounds[a] == t).unwrap_or(0);
            best = Some(Hit { t, object: k, axis, sign: -dir[axis].signum() });
        }
        best
    }

    /// The shaded colour of a hit point: `albedo * (ambient + diffuse)`, which depends on
    /// the point and its normal only, never on the viewpoint. `fp_m` is the size of the
    /// sample's footprint on the surface (metres), used to prefilter the textures.
    pub fn shade(&self, hit: &Hit, p: &Vector3<f64>, fp_m: f64) -> Rgb {
        let mut normal = Vector3::zeros();
        normal[hit.axis] = hit.sign;
        let albedo = self.albedo(hit, p, fp_m);
        let mut light = AMBIENT + DIRECTIONAL * normal.dot(&self.light_dir).max(0.0) as f32;
        for l in &self.lights {
            let to = l - p;
            let d = to.norm();
            let cos = (normal.dot(&to) / d).max(0.0);
            light += POINT * (cos / (1.0 + (d / 2.5).powi(2))) as f32;
        }
        scale(albedo, light).map(|v| v.clamp(0.0, 1.0))
    }

    fn albedo(&self, hit: &Hit, p: &Vector3<f64>, fp: f64) -> Rgb {
        let obj = &self.objects[hit.object];
        if hit.axis != 2 {
            for poster in &self.posters {
                if poster.axis == hit.axis && poster.sign == hit.sign && (p[hit.axis] - poster.plane).abs() < 1e-6 {
                    let u = p[1 - hit.axis];
                    if u >= poster.u.0 && u <= poster.u.1 && p.z >= poster.z.0 && p.z <= poster.z.1 {
                        return poster_albedo(poster, u, p.z, fp);
                    }
                }
            }
        }
        let material = match (hit.axis, hit.sign > 0.0) {
            (2, true) => &obj.up,
            (2, false) => &obj.down,
            _ => &obj.sides,
        };
        // Surface coordinates: floor/ceiling (x, y); walls (along-wall, z).
        let (u, v) = if hit.axis == 2 { (p.x, p.y) } else { (p[1 - hit.axis], p.z) };
        material_albedo(material, u, v, hit.axis, fp)
    }
}

fn material_albedo(material: &Material, u: f64, v: f64, axis: usize, fp: f64) -> Rgb {
    match *material {
        Material::Floor { style, a, b, tile_m, seed } => match style {
            FloorStyle::Tiles => {
                let (iu, iv) = ((u / tile_m).floor() as i64, (v / tile_m).floor() as i64);
                let base = mix(a, b, checker(u, v, tile_m, fp));
                let vary = 0.85 + 0.3 * (0.5 + (hash3(iu, iv, seed) - 0.5) * super::texture::detail(tile_m, fp));
                let mottle = 0.75 + 0.5 * fbm(u, v, 0.12, 3, seed, fp);
                let c = scale(base, vary * mottle);
                let grout = grid_line(u, tile_m, 0.008, fp).max(grid_line(v, tile_m, 0.008, fp));
                mix(c, [0.18, 0.17, 0.16], grout)
            }
            FloorStyle::Planks => {
                let w = 0.18;
                let row = (v / w).floor() as i64;
                let offset = hash3(row, 0, seed) as f64 * 1.2;
                let col = ((u + offset) / 1.2).floor() as i64;
                let tone = 0.75 + 0.4 * hash3(row, col, seed ^ 7);
                let grain = fbm(u * 0.25, v * 6.0, 0.2, 3, seed ^ 3, fp * 6.0);
                let c = scale(mix(a, b, grain), tone);
                let seam = grid_line(v, w, 0.005, fp).max(grid_line(u + offset, 1.2, 0.005, fp));
                mix(c, [0.1, 0.07, 0.05], seam)
            }
            FloorStyle::Carpet => {
                let m = fbm(u, v, 0.15, 4, seed, fp);
                let speck = noise(u, v, 0.02, seed ^ 11, fp);
                scale(mix(a, b, m), 0.8 + 0.35 * speck)
            }
        },
        Material::Ceiling { a, panel_m, seed } => {
            let (iu, iv) = ((u / panel_m).floor() as i64, (v / panel_m).floor() as i64);
            let is_light = hash3(iu, iv, seed) < 0.12;
            let c = if is_light { [1.0, 0.98, 0.92] } else { scale(a, 0.85 + 0.25 * fbm(u, v, 0.1, 3, seed, fp)) };
            let seam = grid_line(u, panel_m, 0.012, fp).max(grid_line(v, panel_m, 0.012, fp));
            mix(c, [0.35, 0.35, 0.37], seam)
        }
        Material::Wall { base, band, band_top_m, pattern, seed } => {
            if v < 0.1 {
                return scale([0.2, 0.18, 0.16], 0.8 + 0.4 * fbm(u, v, 0.05, 2, seed, fp));
            }
            let rail = grid_line(v - band_top_m, 1e3, 0.025, fp);
            let c = if v < band_top_m {
                let stripe = grid_line(u, 0.15, 0.01, fp);
                scale(mix(band, scale(band, 0.6), stripe), 0.8 + 0.35 * fbm(u, v, 0.2, 3, seed ^ 5, fp))
            } else {
                let blotch = fbm(u, v, 0.4, 4, seed, fp);
                let speck = noise(u, v, 0.03, seed ^ 9, fp);
                let paper = match pattern {
                    1 => 0.85 + 0.3 * grid_line(u, 0.2, 0.03, fp),
                    2 => {
                        let a = (((u + v) / 0.25).rem_euclid(1.0) - 0.5).abs();
                        let b = (((u - v) / 0.25).rem_euclid(1.0) - 0.5).abs();
                        0.85 + 0.3 * smooth_step(0.42, 0.03f64.max(fp * 2.0), a.max(b))
                    }
                    _ => 1.0,
                };
                scale(base, (0.66 + 0.45 * blotch + 0.2 * speck) * paper)
            };
            mix(c, [0.92, 0.9, 0.86], rail)
        }
        Material::Door { wood, origin_u, width_m, seed } => {
            let (lu, lv) = ((u - origin_u).clamp(0.0, width_m), v);
            let grain = fbm(lu * 4.0, lv * 0.3, 0.15, 3, seed, fp * 4.0);
            let mut c = scale(wood, 0.7 + 0.5 * grain);
            let frame = lu < 0.06 || lu > width_m - 0.06 || lv > 1.99;
            let inset_u = lu > 0.16 && lu < width_m - 0.16;
            let inset = inset_u && ((lv > 0.25 && lv < 0.95) || (lv > 1.15 && lv < 1.85));
            if frame {
                c = scale(c, 0.6);
            } else if inset {
                c = scale(c, 0.82);
            }
            let handle = (lu - (width_m - 0.12)).abs() < 0.03 && (lv - 1.0).abs() < 0.08;
            if handle || axis == 2 { [0.15, 0.15, 0.17] } else { c }
        }
        Material::Concrete { a, seed } => {
            let n = fbm(u, v, 0.3, 4, seed, fp);
            let spot = 1.0 - 0.3 * smooth_step(0.75, 0.05, noise(u, v, 0.05, seed ^ 13, fp) as f64);
            scale(a, (0.6 + 0.6 * n) * spot)
        }
        Material::Furniture { a, b, pattern, period_m, seed } => {
            let t = match pattern {
                0 => grid_line(u, period_m, period_m * 0.25, fp),
                1 => checker(u, v, period_m, fp),
                _ => smooth_step(0.5, 0.08, fbm(u, v, period_m, 3, seed, fp) as f64),
            };
            scale(mix(a, b, t), 0.8 + 0.35 * fbm(u, v, 0.08, 3, seed ^ 17, fp))
        }
    }
}

/// A poster: white margin, a coloured background, a few discs and bars, text lines.
fn poster_albedo(p: &Poster, u: f64, z: f64, _fp: f64) -> Rgb {
    let (w, h) = (p.u.1 - p.u.0, p.z.1 - p.z.0);
    let (x, y) = (u - p.u.0, z - p.z.0);
    let margin = 0.03;
    if x < margin || y < margin || x > w - margin || y > h - margin {
        return [0.93, 0.93, 0.9];
    }
    let r = |k: i64| hash3(k, 1, p.seed) as f64;
    let mut c = hsv(r(0), 0.3 + 0.5 * r(1), 0.5 + 0.4 * r(2));
    // Text lines in the lower fifth.
    if y < h * 0.2 && y > margin * 2.0 {
        let line = ((y - margin * 2.0) / 0.03).floor() as i64;
        let len = 0.4 + 0.5 * hash3(line, 5, p.seed) as f64;
        if ((y - margin * 2.0) % 0.03) < 0.012 && x < margin + (w - 2.0 * margin) * len {
            return [0.1, 0.1, 0.12];
        }
        return c;
    }
    for k in 0..6i64 {
        let (cx, cy) = (margin + (w - 2.0 * margin) * r(10 + k), h * 0.2 + (h * 0.8 - margin) * r(20 + k));
        let size = (0.05 + 0.2 * r(30 + k)) * w.min(h);
        let inside = if k % 2 == 0 {
            ((x - cx).powi(2) + (y - cy).powi(2)).sqrt() < size
        } else {
            (x - cx).abs() < size && (y - cy).abs() < size * 0.4
        };
        if inside {
            c = hsv(r(40 + k), 0.5 + 0.5 * r(50 + k), 0.3 + 0.7 * r(60 + k));
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wall() -> Material {
        Material::Wall { base: [0.8, 0.7, 0.6], band: [0.3, 0.4, 0.5], band_top_m: 0.9, pattern: 2, seed: 1 }
    }

    fn room() -> Scene {
        let floor = Material::Floor { style: FloorStyle::Tiles, a: [0.7; 3], b: [0.3; 3], tile_m: 0.5, seed: 2 };
        let ceiling = Material::Ceiling { a: [0.9; 3], panel_m: 0.6, seed: 3 };
        Scene {
            objects: vec![
                Object {
                    min: Vector3::new(0.0, 0.0, 0.0),
                    max: Vector3::new(4.0, 3.0, 2.5),
                    shell: true,
                    sides: wall(),
                    up: floor,
                    down: ceiling,
                },
                Object {
                    min: Vector3::new(2.0, 1.0, 0.0),
                    max: Vector3::new(2.5, 1.5, 1.0),
                    shell: false,
                    sides: wall(),
                    up: wall(),
                    down: wall(),
                },
            ],
            posters: vec![],
            lights: vec![Vector3::new(2.0, 1.5, 2.3)],
            light_dir: Vector3::new(0.3, 0.4, 0.866).normalize(),
        }
    }

    #[test]
    fn rays_hit_the_shell_from_inside_and_boxes_from_outside() {
        let s = room();
        let o = Vector3::new(1.0, 1.25, 0.5);
        let h = s.cast(&o, &Vector3::new(1.0, 0.0, 0.0)).unwrap();
        assert_eq!((h.object, h.axis, h.sign), (1, 0, -1.0));
        assert!((h.t - 1.0).abs() < 1e-12);
        let h = s.cast(&o, &Vector3::new(-1.0, 0.0, 0.0)).unwrap();
        assert_eq!((h.object, h.axis, h.sign), (0, 0, 1.0));
        assert!((h.t - 1.0).abs() < 1e-12);
        let h = s.cast(&o, &Vector3::new(0.0, 0.0, -1.0)).unwrap();
        assert_eq!((h.object, h.axis, h.sign), (0, 2, 1.0));
        assert!((h.t - 0.5).abs() < 1e-12);
    }

    #[test]
    fn shading_is_bounded() {
        let s = room();
        let o = Vector3::new(1.0, 1.25, 1.5);
        for k in 0..100 {
            let a = k as f64 * 0.1;
            let d = Vector3::new(a.cos(), a.sin(), (a * 0.7).sin());
            let h = s.cast(&o, &d).unwrap();
            let c = s.shade(&h, &(o + d * h.t), 0.01);
            assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }
}
