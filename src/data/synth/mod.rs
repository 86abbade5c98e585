//! A procedural indoor-scene renderer with exact ground truth (`indoor-geonet synth`).
//!
//! Scenes are built from axis-aligned boxes: a room or ring-corridor shell seen from
//! inside (floor, ceiling, walls) and solid boxes seen from outside (central block,
//! doors, pilasters, pillars, cabinets, tables, crates), plus posters on the walls. Every
//! surface has a procedural texture defined in world coordinates (tiles, planks,
//! carpet, painted walls with wainscot, ceiling panels, wood, concrete, patterned
//! furniture, posters). Shading is Lambertian, `albedo * (ambient + sum of diffuse
//! terms)` from a fixed distant light and point lights under the ceiling, with no
//! shadows or highlights: a surface point looks the same from every viewpoint, so a
//! warp with the true depth and pose reproduces a view exactly up to resampling and
//! occlusion.
//!
//! The camera walks a closed path through free space (a person at eye height with a
//! gait bob, or a lower, smoother robot), with forward motion, turns, small look-around,
//! pitch and roll. It stays at least 0.75 m (horizontally) from every object, so
//! depths stay within about 0.3-10.5 m. Everything is seeded and deterministic.
//!
//! World frame: x, y horizontal, z up (floor z = 0), metres. Camera: x right, y down,
//! z forward. Depth is the camera z coordinate of the surface point seen through the
//! pixel centre; colour is the mean of `samples x samples` rays over the pixel.

mod layout;
mod scene;
mod texture;
mod trajectory;

use std::path::Path;

use nalgebra::{Matrix4, Vector3};
use rayon::prelude::*;

use super::pose_text::format_pose_line;
use super::rng::SplitMix64;
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::io::{DepthMap, RgbImage, write_atomic, write_depth_png, write_rgb};

/// Which kind of scene to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum SceneKind {
    /// A ring corridor around a central block: long views, 90-degree turns.
    Corridor,
    /// A furnished room walked on a loop: clutter, pillars, short and long views.
    Room,
}

impl std::str::FromStr for SceneKind {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "corridor" => Ok(SceneKind::Corridor),
            "room" => Ok(SceneKind::Room),
            _ => Err(Error::invalid("--scene", format!("expected corridor or room, found {s:?}"))),
        }
    }
}

impl std::fmt::Display for SceneKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SceneKind::Corridor => "corridor",
            SceneKind::Room => "room",
        })
    }
}

/// Options of a synthetic sequence.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SynthConfig {
    /// Number of frames.
    pub frames: usize,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Seed of the scene layout, materials and trajectory.
    pub seed: u64,
    /// Corridor or room.
    pub scene: SceneKind,
    /// Frame rate, Hz (timestamps are `index / fps` seconds).
    pub fps: f64,
    /// Horizontal field of view, degrees (fx = fy = (W/2) / tan(hfov/2)).
    pub hfov_deg: f64,
    /// Anti-aliasing: `samples x samples` rays per pixel for the colour.
    pub samples: usize,
}

impl Default for SynthConfig {
    /// 300 frames of 256x144 at 30 Hz, corridor, seed 0, 65-degree field of view, 2x2
    /// samples per pixel.
    fn default() -> Self {
        Self { frames: 300, width: 256, height: 144, seed: 0, scene: SceneKind::Corridor, fps: 30.0, hfov_deg: 65.0, samples: 2 }
    }
}

/// A synthetic sequence: scene, trajectory and camera, ready to render any frame.
#[derive(Debug, Clone)]
pub struct SynthSequence {
    config: SynthConfig,
    scene: scene::Scene,
    trajectory: trajectory::Trajectory,
    intrinsics: Intrinsics,
}

impl SynthSequence {
    /// Builds the scene and trajectory of `config`. Errors: a side outside 2 to
    /// [`crate::data::MAX_SIDE`] pixels, a zero frame count,
    /// a field of view outside (10, 150) degrees, a non-positive frame rate.
    pub fn new(config: SynthConfig) -> Result<Self> {
        let side = 2..=crate::data::MAX_SIDE;
        if !side.contains(&config.width) || !side.contains(&config.height) {
            return Err(Error::invalid(
                "--width/--height",
                format!("must each be 2 to {} pixels, found {}x{}", side.end(), config.width, config.height),
            ));
        }
        if config.frames == 0 {
            return Err(Error::invalid("--frames", "must be at least 1"));
        }
        if !(config.hfov_deg > 10.0 && config.hfov_deg < 150.0) {
            return Err(Error::invalid("--hfov-deg", format!("must be in (10, 150), found {}", config.hfov_deg)));
        }
        if !(config.fps > 0.0 && config.fps.is_finite()) {
            return Err(Error::invalid("--fps", format!("must be positive, found {}", config.fps)));
        }
        if config.samples == 0 || config.samples > 8 {
            return Err(Error::invalid("--samples", format!("must be 1 to 8, found {}", config.samples)));
        }
        let mut rng = SplitMix64::derive(config.seed, &[config.scene as u64]);
        let (scene, trajectory) = match config.scene {
            SceneKind::Corridor => layout::corridor(&mut rng),
            SceneKind::Room => layout::room(&mut rng),
        };
        let intrinsics = Intrinsics::from_hfov(config.width, config.height, config.hfov_deg);
        Ok(Self { config, scene, trajectory, intrinsics })
    }

    /// The options it was built from.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// Intrinsics of the rendered images, pixels.
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// Timestamp of frame `index`, seconds.
    pub fn timestamp(&self, index: usize) -> f64 {
        index as f64 / self.config.fps
    }

    /// Camera-to-world pose of frame `index` (metres; world z up).
    pub fn world_from_cam(&self, index: usize) -> Matrix4<f64> {
        self.trajectory.world_from_cam(self.timestamp(index))
    }

    /// Renders frame `index`: colour (planar RGB in [0, 1]) and depth (camera z,
    /// metres; 0 where a ray escapes, which a closed scene never lets happen).
    pub fn render(&self, index: usize) -> (RgbImage, DepthMap) {
        self.render_pose(&self.world_from_cam(index))
    }

    /// Renders the view of a camera at `world_from_cam` (see [`Self::render`]).
    pub fn render_pose(&self, world_from_cam: &Matrix4<f64>) -> (RgbImage, DepthMap) {
        let (w, h, s) = (self.config.width, self.config.height, self.config.samples);
        let k = self.intrinsics;
        let r = world_from_cam.fixed_view::<3, 3>(0, 0).into_owned();
        let origin = Vector3::new(world_from_cam[(0, 3)], world_from_cam[(1, 3)], world_from_cam[(2, 3)]);
        let n = w * h;
        let mut rgb = vec![0f32; 3 * n];
        let mut depth = vec![0f32; n];
        for i in 0..h {
            for j in 0..w {
                // Depth from the ray through the pixel centre; dir_cam.z = 1 so t = z.
                let dir_cam = Vector3::new((j as f64 - k.cx) / k.fx, (i as f64 - k.cy) / k.fy, 1.0);
                if let Some(hit) = self.scene.cast(&origin, &(r * dir_cam)) {
                    depth[i * w + j] = hit.t as f32;
                }
                let mut acc = [0f32; 3];
                for a in 0..s {
                    for b in 0..s {
                        let (dy, dx) = ((a as f64 + 0.5) / s as f64 - 0.5, (b as f64 + 0.5) / s as f64 - 0.5);
                        let dir_cam = Vector3::new((j as f64 + dx - k.cx) / k.fx, (i as f64 + dy - k.cy) / k.fy, 1.0);
                        let dir = r * dir_cam;
                        if let Some(hit) = self.scene.cast(&origin, &dir) {
                            // Footprint of the pixel on the surface: range / fx, stretched
                            // by the incidence angle.
                            let len = dir.norm();
                            let cos = (dir[hit.axis].abs() / len).max(0.2);
                            let fp = hit.t * len / k.fx / cos;
                            let c = self.scene.shade(&hit, &(origin + dir * hit.t), fp);
                            for ch in 0..3 {
                                acc[ch] += c[ch];
                            }
                        }
                    }
                }
                for ch in 0..3 {
                    rgb[ch * n + i * w + j] = acc[ch] / (s * s) as f32;
                }
            }
        }
        (RgbImage { width: w, height: h, data: rgb }, DepthMap { width: w, height: h, data_m: depth })
    }

    /// Renders every frame (in parallel) and writes the TUM RGB-D layout into `out`:
    /// `rgb/<t>.png` (8-bit), `depth/<t>.png` (16-bit, 5000 per metre, 0 = none),
    /// `rgb.txt`, `depth.txt`, `groundtruth.txt` (`timestamp tx ty tz qx qy qz qw`,
    /// camera-to-world) and `calibration.txt` (`fx fy cx cy`). Every file is written
    /// atomically; `progress` shows an indicatif bar on a terminal.
    pub fn write_tum(&self, out: &Path, progress: bool) -> Result<()> {
        for sub in ["rgb", "depth"] {
            let d = out.join(sub);
            std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
        }
        let bar = if progress { indicatif::ProgressBar::new(self.config.frames as u64) } else { indicatif::ProgressBar::hidden() };
        let stamp = |i: usize| format!("{:.6}", self.timestamp(i));
        (0..self.config.frames).into_par_iter().try_for_each(|i| -> Result<()> {
            let (rgb, depth) = self.render(i);
            write_rgb(&out.join(format!("rgb/{}.png", stamp(i))), &rgb.data, rgb.width, rgb.height)?;
            write_depth_png(&out.join(format!("depth/{}.png", stamp(i))), &depth, super::readers::tum::TUM_DEPTH_UNITS_PER_M)?;
            bar.inc(1);
            Ok(())
        })?;
        bar.finish_and_clear();
        let header = |what: &str| format!("# {what}\n# indoor-geonet synth: scene {} seed {}\n", self.config.scene, self.config.seed);
        let mut rgb_txt = header("color images") + "# timestamp filename\n";
        let mut depth_txt = header("depth maps (16-bit PNG, 5000 per metre, camera z)") + "# timestamp filename\n";
        let mut gt_txt = header("ground truth trajectory (camera-to-world)") + "# timestamp tx ty tz qx qy qz qw\n";
        for i in 0..self.config.frames {
            let t = stamp(i);
            rgb_txt += &format!("{t} rgb/{t}.png\n");
            depth_txt += &format!("{t} depth/{t}.png\n");
            gt_txt += &(format_pose_line(self.timestamp(i), &self.world_from_cam(i)) + "\n");
        }
        let k = self.intrinsics;
        let calib = format!("{} {} {} {}\n", k.fx, k.fy, k.cx, k.cy);
        for (name, text) in [("rgb.txt", rgb_txt), ("depth.txt", depth_txt), ("groundtruth.txt", gt_txt), ("calibration.txt", calib)] {
            write_atomic(&out.join(name), |f| f.write_all(text.as_bytes()))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(scene: SceneKind, seed: u64) -> SynthSequence {
        SynthSequence::new(SynthConfig { frames: 300, width: 40, height: 24, seed, scene, samples: 1, ..SynthConfig::default() }).unwrap()
    }

    #[test]
    fn depth_stays_in_range_and_rays_never_escape() {
        for scene in [SceneKind::Corridor, SceneKind::Room] {
            for seed in 0..6 {
                let s = small(scene, seed);
                for i in (0..300).step_by(23) {
                    let (_, d) = s.render(i);
                    let (lo, hi) = d.data_m.iter().fold((f32::MAX, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
                    assert!(lo > 0.3 && hi < 12.0, "{scene} seed {seed} frame {i}: depth {lo}..{hi}");
                }
            }
        }
    }

    #[test]
    fn deterministic_and_textured() {
        let a = small(SceneKind::Room, 3).render(5);
        let b = small(SceneKind::Room, 3).render(5);
        assert_eq!(a, b);
        let c = small(SceneKind::Room, 4).render(5);
        assert_ne!(a.0, c.0);
        // Rich texture: neighbouring pixels differ noticeably on average.
        let img = &a.0;
        let grad: f32 = (0..img.height * (img.width - 1))
            .map(|k| {
                let (i, j) = (k / (img.width - 1), k % (img.width - 1));
                (img.data[i * img.width + j + 1] - img.data[i * img.width + j]).abs()
            })
            .sum::<f32>()
            / (img.height * (img.width - 1)) as f32;
        assert!(grad > 0.01, "mean gradient {grad}");
    }

    #[test]
    fn the_camera_moves_smoothly() {
        let s = small(SceneKind::Corridor, 1);
        for i in 1..300 {
            let (a, b) = (s.world_from_cam(i - 1), s.world_from_cam(i));
            let step = (b.fixed_view::<3, 1>(0, 3) - a.fixed_view::<3, 1>(0, 3)).norm();
            assert!(step > 0.005 && step < 0.08, "frame {i}: step {step} m");
            let rel = a.fixed_view::<3, 3>(0, 0).transpose() * b.fixed_view::<3, 3>(0, 0);
            let angle = ((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
            assert!(angle < 4.0, "frame {i}: turn {angle} deg");
        }
    }
}
