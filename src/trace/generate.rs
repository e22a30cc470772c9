//! Ray generators: the paper's random rays and a pinhole camera's.

use super::Ray;
use glam::Vec3;

/// The paper's random rays: origin uniform in the box `[lo, hi]`,
/// direction uniform on the sphere; deterministic for a seed. The first
/// `n` rays of [`RandomRays`].
pub fn random_rays(n: usize, lo: Vec3, hi: Vec3, seed: u64) -> Vec<Ray> {
    RandomRays::new(lo, hi, seed).take(n).collect()
}

/// [`random_rays`] as an endless iterator: taking them in batches gives
/// the same sequence as taking them at once, so a caller can trace any
/// number of them in bounded memory.
#[derive(Clone, Debug)]
pub struct RandomRays {
    x: u64,
    lo: Vec3,
    hi: Vec3,
}

impl RandomRays {
    pub fn new(lo: Vec3, hi: Vec3, seed: u64) -> Self {
        RandomRays { x: seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1, lo, hi }
    }
    fn f(&mut self) -> f32 {
        self.x ^= self.x << 13;
        self.x ^= self.x >> 7;
        self.x ^= self.x << 17;
        (self.x >> 40) as f32 / (1u64 << 24) as f32
    }
}

impl Iterator for RandomRays {
    type Item = Ray;
    fn next(&mut self) -> Option<Ray> {
        let o = self.lo + Vec3::new(self.f(), self.f(), self.f()) * (self.hi - self.lo);
        let z = 2.0 * self.f() - 1.0;
        let phi = std::f32::consts::TAU * self.f();
        let s = (1.0 - z * z).max(0.0).sqrt();
        Some(Ray::new(o, Vec3::new(s * phi.cos(), s * phi.sin(), z), 0.0, f32::INFINITY))
    }
}

/// Primary rays of a pinhole camera at `eye` looking at `at` with a
/// vertical field of view of `fov_deg`, `width × height` pixels in row
/// order from the top left, one ray through each pixel centre.
pub fn pinhole_rays(width: usize, height: usize, eye: Vec3, at: Vec3, fov_deg: f32) -> Vec<Ray> {
    let CameraBasis { forward: fw, right, up } = CameraBasis::look_at(eye, at);
    let tan = (fov_deg.to_radians() * 0.5).tan();
    let aspect = width as f32 / height.max(1) as f32;
    let mut rays = Vec::with_capacity(width * height);
    for y in 0..height {
        for x in 0..width {
            let px = (2.0 * (x as f32 + 0.5) / width as f32 - 1.0) * tan * aspect;
            let py = (1.0 - 2.0 * (y as f32 + 0.5) / height as f32) * tan;
            rays.push(Ray::new(eye, (fw + right * px + up * py).normalize(), 0.0, f32::INFINITY));
        }
    }
    rays
}

/// The orthonormal frame of [`pinhole_rays`]' camera at `eye` looking at
/// `at`: `up` is as near +Y as `forward` allows (+Z when looking along Y).
/// Shading that must agree with the rays' screen axes uses this.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraBasis {
    /// Unit view direction (-Z where `at` is `eye`).
    pub forward: Vec3,
    /// Unit screen x, to the right.
    pub right: Vec3,
    /// Unit screen y, up.
    pub up: Vec3,
}

impl CameraBasis {
    pub fn look_at(eye: Vec3, at: Vec3) -> CameraBasis {
        let forward = (at - eye).normalize_or(Vec3::NEG_Z);
        let up0 = if forward.cross(Vec3::Y).length() < 1e-3 { Vec3::Z } else { Vec3::Y };
        let right = forward.cross(up0).normalize();
        CameraBasis { forward, right, up: right.cross(forward) }
    }
}

/// A camera position framing the box `[lo, hi]`: looking at its centre
/// from a little above and to the side, far enough for a 45° view.
pub fn framing_eye(lo: Vec3, hi: Vec3) -> Vec3 {
    let c = (lo + hi) * 0.5;
    let r = ((hi - lo).length() * 0.5).max(1e-6);
    c + Vec3::new(0.35, 0.25, 1.0).normalize() * r * 2.4
}
