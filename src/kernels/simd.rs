//! Wider vectors without a `target-cpu` build flag.

/// `$vis fn $name(args) $body`, with the body compiled twice: for baseline x86-64 (SSE2, 4 f32
/// lanes) and for AVX2 (8 lanes), the latter picked at run time when the CPU has it. The kernels'
/// loops auto-vectorise; this doubles their width without a `target-cpu` build flag. Both versions
/// give the same bits: Rust never contracts a·b + c into an FMA, so only the vector width changes.
macro_rules! avx2_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) {
            #[inline(always)]
            fn imp($($a: $t),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn avx2($($a: $t),*) {
                imp($($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                return unsafe { avx2($($a),*) };
            }
            imp($($a),*)
        }
    };
}
pub(crate) use avx2_dispatch;
