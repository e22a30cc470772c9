//! Byte sizes from element types: a GPU buffer, upload, readback or budget
//! estimate that holds `n` values of some `T` is `size_of::<T>() × n`,
//! written once here rather than as a literal product at each site.

/// Bytes of a buffer bound in a slot that its entry point does not use: a
/// binding must hold a buffer, and 16 bytes is the smallest that any
/// binding's type (up to a `vec4`) accepts.
pub const UNUSED_SLOT_BYTES: u64 = 16;

/// Bytes of `n` values of `T`; `None` past `u64`.
pub const fn checked_bytes_of<T>(n: u64) -> Option<u64> {
    (size_of::<T>() as u64).checked_mul(n)
}

/// Bytes of `n` values of `T` in a budget estimate: `u64::MAX` past `u64`,
/// which no budget holds (an estimate is only compared; what is allocated
/// or read goes through `GpuContext::bytes_for`, which refuses it).
pub const fn bytes_of<T>(n: u64) -> u64 {
    match checked_bytes_of::<T>(n) {
        Some(b) => b,
        None => u64::MAX,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_counts_times_element_sizes_and_overflow_is_caught() {
        assert_eq!(bytes_of::<u32>(3), 12);
        assert_eq!(bytes_of::<[u32; 2]>(5), 40);
        assert_eq!(bytes_of::<crate::bvh::Node>(2), 64);
        assert_eq!(bytes_of::<()>(u64::MAX), 0);
        assert_eq!(checked_bytes_of::<u64>(u64::MAX / 8), Some(u64::MAX / 8 * 8));
        assert_eq!(checked_bytes_of::<u64>(u64::MAX / 8 + 1), None);
        assert_eq!(bytes_of::<u64>(u64::MAX / 8 + 1), u64::MAX);
    }
}
