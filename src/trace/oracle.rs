//! The test oracle's comparison: how far a trace agrees with reference
//! closest hits (a brute force, or another BVH).

use super::Hit;

/// Fraction of rays on which `mine` agrees with reference closest hits
/// `(t, triangle id)` (`u32::MAX` for a miss): the same hit or miss, and
/// hits within 1e-4 relative in t. Ids are not compared: on a shared edge
/// two triangles are hit at the same t.
pub fn agreement(mine: &[Hit], reference: &[(f32, u32)]) -> f64 {
    let ok = mine
        .iter()
        .zip(reference)
        .filter(|&(m, &(t, id))| match (m.is_hit(), id != u32::MAX) {
            (false, false) => true,
            (true, true) => (m.t - t).abs() <= 1e-4 * t.abs().max(1e-20),
            _ => false,
        })
        .count();
    ok as f64 / mine.len().max(1) as f64
}
