//! The f32 view of a CPU storage that every custom op starts from.

use candle_core::{CpuStorage, Layout, Result};

/// All of `s`'s f32 values (`op` and `what` name the kernel and operand in the error).
pub(crate) fn f32_data<'a>(s: &'a CpuStorage, op: &str, what: &str) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        _ => candle_core::bail!("{op}: {what} must be f32"),
    }
}

/// The values `l` addresses, from its start offset on (for strided operands).
pub(crate) fn f32_from_offset<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
    what: &str,
) -> Result<&'a [f32]> {
    Ok(&f32_data(s, op, what)?[l.start_offset()..])
}

/// The values of a contiguous layout, exactly.
pub(crate) fn f32_contiguous<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
    what: &str,
) -> Result<&'a [f32]> {
    let v = f32_data(s, op, what)?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: {what} must be contiguous"),
    }
}
