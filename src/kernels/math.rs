//! exp, sigmoid and tanh as straight-line float arithmetic, so that the kernels' loops over them
//! vectorise (libm's `expf` / `tanhf` are scalar calls: the GRU's gates and the attention
//! softmax spent ≈ 14 % of the shipped model's forward in them, perf). Accuracy: exp within 2e-7
//! relative, sigmoid and tanh within 2e-7 absolute (`tests`), far inside the parity tolerances.

/// e^x: x = n·ln 2 + r with |r| ≤ ln 2 / 2, e^r by Cephes' expf polynomial, 2^n from the exponent
/// bits. Inputs are clamped to [−87, 88] (e^−87 ≈ 1.6e−38 stands in for smaller results, which
/// every caller here adds to 1 or to a softmax maximum's e^0); NaN stays NaN.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    // Round to nearest by the 1.5·2²³ trick; t's low mantissa bits then hold n.
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_2e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 0.166_666_65;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let k = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    y * f32::from_bits((k.wrapping_add(127) as u32) << 23)
}

/// 1 / (1 + e^−x), as candle's sigmoid.
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    (exp(-x) + 1.0).recip()
}

/// tanh x = 1 − 2 / (e^{2x} + 1): ±1 in the tails, and within an f32 rounding of 1 (absolute)
/// near 0.
#[inline(always)]
pub(crate) fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_sigmoid_tanh_are_accurate() {
        for i in -200_000..200_000 {
            let x = i as f32 * 4.4e-4;
            let e = (x as f64).exp();
            if x >= -87.0 {
                assert!(((exp(x) as f64 - e) / e).abs() < 2e-7, "exp {x}");
            }
            let s = 1.0 / (1.0 + (-(x as f64)).exp());
            assert!((sigmoid(x) as f64 - s).abs() < 2e-7, "sigmoid {x}");
            assert!(
                (tanh(x) as f64 - (x as f64).tanh()).abs() < 2e-7,
                "tanh {x}"
            );
        }
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1e30) < 2e-38 && exp(-1e30) >= 0.0);
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(sigmoid(1e30), 1.0);
        assert_eq!(tanh(1e30), 1.0);
        assert_eq!(tanh(-1e30), -1.0);
    }
}
