//! Smooth camera trajectories: a base path through free space, walked at a varying
//! speed with sway, bob, and small look-around, pitch and roll.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Matrix3, Matrix4, Vector2, Vector3};

/// A closed horizontal path, parameterised by (approximate) arc length.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Path {
    /// The rectangle `[x0, x1] x [y0, y1]` with corners rounded at radius `r`,
    /// counter-clockwise from `(x0 + r, y0)`.
    RoundedRect { x0: f64, y0: f64, x1: f64, y1: f64, r: f64 },
    /// A wobbly ellipse around `(cx, cy)` with semi-axes `a`, `b`.
    Ellipse { cx: f64, cy: f64, a: f64, b: f64, wobble: f64, phase: f64 },
}

impl Path {
    /// Total length, metres.
    pub fn length(&self) -> f64 {
        match *self {
            Path::RoundedRect { x0, y0, x1, y1, r } => 2.0 * (x1 - x0 - 2.0 * r) + 2.0 * (y1 - y0 - 2.0 * r) + TAU * r,
            Path::Ellipse { a, b, .. } => TAU * (a + b) / 2.0,
        }
    }

    /// Position and heading (radians from +x, counter-clockwise) at arc length `s`.
    pub fn at(&self, s: f64) -> (Vector2<f64>, f64) {
        let s = s.rem_euclid(self.length());
        match *self {
            Path::RoundedRect { x0, y0, x1, y1, r } => {
                let (lx, ly, arc) = (x1 - x0 - 2.0 * r, y1 - y0 - 2.0 * r, FRAC_PI_2 * r);
                // (length, start point, heading, arc centre) of the four straight + arc pairs.
                let sides = [
                    (lx, Vector2::new(x0 + r, y0), 0.0, Vector2::new(x1 - r, y0 + r)),
                    (ly, Vector2::new(x1, y0 + r), FRAC_PI_2, Vector2::new(x1 - r, y1 - r)),
                    (lx, Vector2::new(x1 - r, y1), PI, Vector2::new(x0 + r, y1 - r)),
                    (ly, Vector2::new(x0, y1 - r), 1.5 * PI, Vector2::new(x0 + r, y0 + r)),
                ];
                let mut rest = s;
                for (len, start, heading, centre) in sides {
                    if rest <= len {
                        return (start + Vector2::new(heading.cos(), heading.sin()) * rest, heading);
                    }
                    rest -= len;
                    if rest <= arc {
                        let angle = heading - FRAC_PI_2 + rest / r;
                        return (centre + Vector2::new(angle.cos(), angle.sin()) * r, heading + rest / r);
                    }
                    rest -= arc;
                }
                (Vector2::new(x0 + r, y0), 0.0)
            }
            Path::Ellipse { .. } => {
                let p = self.ellipse_point(s);
                let d = self.ellipse_point(s + 1e-4) - self.ellipse_point(s - 1e-4);
                (p, d.y.atan2(d.x))
            }
        }
    }

    fn ellipse_point(&self, s: f64) -> Vector2<f64> {
        let Path::Ellipse { cx, cy, a, b, wobble, phase } = *self else { unreachable!("ellipse_point on a rectangle") };
        let theta = s / ((a + b) / 2.0);
        let k = 1.0 + wobble * (2.0 * theta + phase).sin();
        Vector2::new(cx + a * k * theta.cos(), cy + b * k * theta.sin())
    }
}

/// A camera moving along a [`Path`].
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Trajectory {
    pub path: Path,
    /// Arc length at t = 0, metres.
    pub s0: f64,
    /// +1 counter-clockwise, -1 clockwise.
    pub direction: f64,
    /// Mean speed, m/s.
    pub speed: f64,
    /// Mean camera height, metres.
    pub height: f64,
    /// Vertical bob amplitude (m) and frequency (Hz).
    pub bob: (f64, f64),
    /// Lateral sway amplitude, metres.
    pub sway: f64,
    /// Look-around yaw amplitude and constant bias to the left (radians).
    pub yaw: (f64, f64),
    /// Mean pitch and its amplitude (radians, positive up).
    pub pitch: (f64, f64),
    /// Roll amplitude, radians.
    pub roll: f64,
    /// Phases of the oscillations.
    pub phases: [f64; 7],
}

impl Trajectory {
    /// Ground position (metres) after `t` seconds.
    fn ground(&self, t: f64) -> (Vector2<f64>, f64) {
        let omega = TAU * 0.15;
        let s = self.s0
            + self.direction
                * (self.speed * t + 0.12 * self.speed / omega * (1.0 - (omega * t + self.phases[0]).cos() + self.phases[0].cos() - 1.0));
        let (p, mut heading) = self.path.at(s);
        if self.direction < 0.0 {
            heading += PI;
        }
        let left = Vector2::new(-heading.sin(), heading.cos());
        (p + left * self.sway * (TAU * 0.21 * t + self.phases[1]).sin(), heading)
    }

    /// The camera-to-world pose at `t` seconds (camera x right, y down, z forward).
    pub fn world_from_cam(&self, t: f64) -> Matrix4<f64> {
        let (p, heading) = self.ground(t);
        let ph = &self.phases;
        let yaw =
            heading + self.direction * self.yaw.1 + self.yaw.0 * ((TAU * 0.13 * t + ph[2]).sin() + 0.4 * (TAU * 0.37 * t + ph[3]).sin());
        let pitch = self.pitch.0 + self.pitch.1 * (TAU * 0.11 * t + ph[4]).sin();
        let roll = self.roll * (TAU * 0.19 * t + ph[5]).sin();
        let z = self.height + self.bob.0 * (TAU * self.bob.1 * t + ph[6]).sin();
        let forward = Vector3::new(yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), pitch.sin());
        let right0 = forward.cross(&Vector3::z()).normalize();
        let down0 = forward.cross(&right0);
        let (sr, cr) = roll.sin_cos();
        let right = right0 * cr + down0 * sr;
        let down = down0 * cr - right0 * sr;
        let r = Matrix3::from_columns(&[right, down, forward]);
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(p.x, p.y, z));
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounded_rect_is_continuous_and_closed() {
        let p = Path::RoundedRect { x0: 1.0, y0: 1.0, x1: 9.0, y1: 6.0, r: 0.6 };
        let len = p.length();
        let mut prev = p.at(0.0);
        for k in 1..=2000 {
            let cur = p.at(len * k as f64 / 2000.0);
            assert!((cur.0 - prev.0).norm() < 1.5 * len / 2000.0 + 1e-9, "jump at {k}");
            prev = cur;
        }
        assert!((p.at(len).0 - p.at(0.0).0).norm() < 1e-9);
    }

    #[test]
    fn poses_are_rotations_with_camera_axes() {
        let t = Trajectory {
            path: Path::Ellipse { cx: 0.0, cy: 0.0, a: 2.0, b: 1.0, wobble: 0.05, phase: 0.3 },
            s0: 0.0,
            direction: 1.0,
            speed: 1.0,
            height: 1.5,
            bob: (0.0, 2.0),
            sway: 0.0,
            yaw: (0.0, 0.0),
            pitch: (0.0, 0.0),
            roll: 0.0,
            phases: [0.0; 7],
        };
        let m = t.world_from_cam(0.0);
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-9);
        assert!((r.determinant() - 1.0).abs() < 1e-9);
        // Level camera: its y axis (down) is world -z.
        assert!((r.column(1) - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-9);
        assert!((m[(2, 3)] - 1.5).abs() < 1e-12);
    }
}
