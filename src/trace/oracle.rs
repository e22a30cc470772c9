//! The test oracle's comparison: how far a trace agrees with reference
//! closest hits (a brute force, or another BVH).

use super::Hit;

/// A reference closest hit: its distance and the triangle's original id,
/// or [`RefHit::MISS`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefHit {
    pub t: f32,
    /// The triangle's id; `u32::MAX` for a miss.
    pub tri: u32,
}

impl RefHit {
    /// No hit.
    pub const MISS: RefHit = RefHit { t: f32::INFINITY, tri: u32::MAX };

    pub fn is_hit(&self) -> bool {
        self.tri != u32::MAX
    }
}

/// Fraction of rays on which `mine` agrees with `reference`: the same hit
/// or miss, and hits within 1e-4 relative in t. Ids are not compared: on a
/// shared edge two triangles are hit at the same t.
pub fn agreement(mine: &[Hit], reference: &[RefHit]) -> f64 {
    let ok = mine
        .iter()
        .zip(reference)
        .filter(|&(m, r)| match (m.is_hit(), r.is_hit()) {
            (false, false) => true,
            (true, true) => (m.t - r.t).abs() <= 1e-4 * r.t.abs().max(1e-20),
            _ => false,
        })
        .count();
    ok as f64 / mine.len().max(1) as f64
}
