//! Byte sizes as the flags give them and as messages print them.

/// A byte size: a number (decimals allowed) and an optional binary unit.
/// Past 2^64 bytes is an error, not a saturated value.
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t.find(|c: char| !c.is_ascii_digit() && c != '.').unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let bad = || format!("{s:?} is not a size like 64MiB");
    let past = || format!("{s:?} is more than 2^64 bytes");
    let mul: u64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kib" | "kb" => 1 << 10,
        "m" | "mib" | "mb" => 1 << 20,
        "g" | "gib" | "gb" => 1 << 30,
        "t" | "tib" | "tb" => 1 << 40,
        u => return Err(format!("unknown size unit {u:?} (use B, KiB, MiB, GiB, TiB)")),
    };
    let bytes: u128 = if num.contains('.') {
        let v: f64 = num.parse().map_err(|_| bad())?;
        let b = v * mul as f64;
        // 2^64 as f64: anything at or past it does not fit (NaN neither).
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(b < 18_446_744_073_709_551_616.0) {
            return Err(past());
        }
        b as u128
    } else {
        let v: u128 = num.parse().map_err(|e: std::num::ParseIntError| {
            if *e.kind() == std::num::IntErrorKind::PosOverflow { past() } else { bad() }
        })?;
        v.checked_mul(mul as u128).ok_or_else(past)?
    };
    u64::try_from(bytes).map_err(|_| past())
}

/// A GPU budget: a size, at least the build's minimum.
pub fn parse_budget(s: &str) -> Result<u64, String> {
    let b = parse_size(s)?;
    let min = mlbvh::MIN_BUDGET_BYTES;
    if b < min {
        return Err(format!("{b} bytes is below the minimum of {} MiB", min >> 20));
    }
    Ok(b)
}

/// Bytes as messages print them: MiB with one decimal.
pub fn mib(b: u64) -> String {
    format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64)
}
