//! The SIMD lanes the tile kernels run on, chosen once per process from what the CPU has.
//!
//! The kernels in [`super::raster`] are written once, generic over [`Lanes`]: four `f32` in an
//! SSE2 register (`wide::f32x4`, every x86-64 CPU and the portable fallback elsewhere) or eight
//! in an AVX2 register with fused multiply-add ([`F32x8`], x86-64 CPUs since about 2013). Both
//! passes run eight lanes where the CPU has them: a row of a splat's box is a few to sixteen
//! pixels at the mapping resolution, and measured in the mapper (BENCHMARKS.md, session 19)
//! eight lanes beat four in both passes.
//!
//! [`Simd::detect`] asks the CPU; only a detected [`Simd::Avx2Fma`] can reach the AVX2 code,
//! which is what makes its `unsafe` intrinsics sound (the token inside cannot be made
//! elsewhere). Both variants are tested against the `f64` reference.

use std::ops::{Add, AddAssign, BitAnd, Div, Mul, Neg, Not, Sub};

use wide::{CmpEq, CmpGe, CmpGt, CmpLt, f32x4};

/// Which lanes the fast CPU rasteriser runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Simd {
    /// Four lanes (SSE2 on x86-64; what `wide` compiles to elsewhere).
    Sse2,
    /// Eight lanes with fused multiply-add; only [`Simd::detect`] makes one.
    Avx2Fma(Avx2Token),
}

/// Proof that the running CPU has AVX2 and FMA (private field: only [`Simd::detect`] makes it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx2Token(());

impl Simd {
    /// The widest lanes this CPU runs.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return Self::Avx2Fma(Avx2Token(()));
        }
        Self::Sse2
    }

    /// [`Simd::detect`], unless the environment variable `SCOUT_SIMD` is `sse2`: then the
    /// four-lane path, so a run can be compared with the narrower lanes (benchmarks) or pinned
    /// to one rounding on every machine. Any other value is the widest available.
    pub fn preferred() -> Self {
        match std::env::var("SCOUT_SIMD") {
            Ok(value) if value.eq_ignore_ascii_case("sse2") => Self::Sse2,
            _ => Self::detect(),
        }
    }

    /// Every variant this CPU runs, narrowest first (the tests run each).
    pub fn available() -> Vec<Self> {
        let best = Self::detect();
        if best == Self::Sse2 { vec![Self::Sse2] } else { vec![Self::Sse2, best] }
    }

    /// How logs and benchmark tables name it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sse2 => "SSE2",
            Self::Avx2Fma(_) => "AVX2+FMA",
        }
    }
}

/// A register of `WIDTH` `f32` lanes. A mask is a value of the same type with every bit of a
/// lane set (true) or clear (false), as the compare instructions make them.
pub(super) trait Lanes:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + BitAnd<Output = Self>
    + Not<Output = Self>
    + AddAssign
{
    const WIDTH: usize;
    fn splat(v: f32) -> Self;
    /// `[0, 1, …, WIDTH - 1]`.
    fn offsets() -> Self;
    /// `a[i..i + WIDTH]`.
    fn load(a: &[f32], i: usize) -> Self;
    /// Writes `a[i..i + WIDTH]`.
    fn store(self, a: &mut [f32], i: usize);
    fn min(self, other: Self) -> Self;
    fn max(self, other: Self) -> Self;
    fn cmp_eq(self, other: Self) -> Self;
    fn cmp_ge(self, other: Self) -> Self;
    fn cmp_gt(self, other: Self) -> Self;
    fn cmp_lt(self, other: Self) -> Self;
    /// Per lane: `if self { t } else { f }` (`self` a mask).
    fn blend(self, t: Self, f: Self) -> Self;
    /// Lanes of the mask `self` that are set.
    fn count(self) -> u32;
    fn any(self) -> bool {
        self.count() > 0
    }
    fn none(self) -> bool {
        self.count() == 0
    }
    /// `e^x` for `x` in `[-80, 0]` (the callers clamp).
    fn exp_nonpositive(self) -> Self;
    /// The sum of the lanes, in a fixed order.
    fn reduce_add(self) -> f32;
}

impl Lanes for f32x4 {
    const WIDTH: usize = 4;
    #[inline(always)]
    fn splat(v: f32) -> Self {
        f32x4::splat(v)
    }
    #[inline(always)]
    fn offsets() -> Self {
        f32x4::from([0.0, 1.0, 2.0, 3.0])
    }
    #[inline(always)]
    fn load(a: &[f32], i: usize) -> Self {
        let lanes: [f32; 4] = a[i..i + 4].try_into().expect("a range of four is four lanes");
        f32x4::new(lanes)
    }
    #[inline(always)]
    fn store(self, a: &mut [f32], i: usize) {
        a[i..i + 4].copy_from_slice(&self.to_array());
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        f32x4::min(self, other)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        f32x4::max(self, other)
    }
    #[inline(always)]
    fn cmp_eq(self, other: Self) -> Self {
        CmpEq::cmp_eq(self, other)
    }
    #[inline(always)]
    fn cmp_ge(self, other: Self) -> Self {
        CmpGe::cmp_ge(self, other)
    }
    #[inline(always)]
    fn cmp_gt(self, other: Self) -> Self {
        CmpGt::cmp_gt(self, other)
    }
    #[inline(always)]
    fn cmp_lt(self, other: Self) -> Self {
        CmpLt::cmp_lt(self, other)
    }
    #[inline(always)]
    fn blend(self, t: Self, f: Self) -> Self {
        f32x4::blend(self, t, f)
    }
    #[inline(always)]
    fn count(self) -> u32 {
        self.move_mask().count_ones()
    }
    #[inline(always)]
    fn exp_nonpositive(self) -> Self {
        self.exp()
    }
    #[inline(always)]
    fn reduce_add(self) -> f32 {
        f32x4::reduce_add(self)
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) use avx2::F32x8;

/// Eight lanes in an AVX2 register. Every intrinsic here needs AVX2 and FMA; the kernels run
/// this type only inside `#[target_feature(enable = "avx2,fma")]` functions reached through an
/// [`Avx2Token`], so the CPU has them whenever this code runs.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use std::arch::x86_64::*;
    use std::ops::{Add, AddAssign, BitAnd, Div, Mul, Neg, Not, Sub};

    use super::Lanes;

    #[derive(Clone, Copy, Debug)]
    pub(in crate::gpu::fast) struct F32x8(__m256);

    macro_rules! binary {
        ($trait:ident, $method:ident, $intrinsic:ident) => {
            impl $trait for F32x8 {
                type Output = Self;
                #[inline(always)]
                fn $method(self, other: Self) -> Self {
                    // SAFETY: see the module doc (AVX2 and FMA are present).
                    Self(unsafe { $intrinsic(self.0, other.0) })
                }
            }
        };
    }
    binary!(Add, add, _mm256_add_ps);
    binary!(Sub, sub, _mm256_sub_ps);
    binary!(Mul, mul, _mm256_mul_ps);
    binary!(Div, div, _mm256_div_ps);
    binary!(BitAnd, bitand, _mm256_and_ps);

    impl AddAssign for F32x8 {
        #[inline(always)]
        fn add_assign(&mut self, other: Self) {
            *self = *self + other;
        }
    }

    impl Neg for F32x8 {
        type Output = Self;
        #[inline(always)]
        fn neg(self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_xor_ps(self.0, _mm256_set1_ps(-0.0)) })
        }
    }

    impl Not for F32x8 {
        type Output = Self;
        #[inline(always)]
        fn not(self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_xor_ps(self.0, _mm256_castsi256_ps(_mm256_set1_epi32(-1))) })
        }
    }

    impl Lanes for F32x8 {
        const WIDTH: usize = 8;
        #[inline(always)]
        fn splat(v: f32) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_set1_ps(v) })
        }
        #[inline(always)]
        fn offsets() -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0) })
        }
        #[inline(always)]
        fn load(a: &[f32], i: usize) -> Self {
            let lanes = &a[i..i + 8];
            // SAFETY: `lanes` is eight readable `f32`; the load is unaligned.
            Self(unsafe { _mm256_loadu_ps(lanes.as_ptr()) })
        }
        #[inline(always)]
        fn store(self, a: &mut [f32], i: usize) {
            let lanes = &mut a[i..i + 8];
            // SAFETY: `lanes` is eight writable `f32`; the store is unaligned.
            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), self.0) }
        }
        #[inline(always)]
        fn min(self, other: Self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_min_ps(self.0, other.0) })
        }
        #[inline(always)]
        fn max(self, other: Self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_max_ps(self.0, other.0) })
        }
        #[inline(always)]
        fn cmp_eq(self, other: Self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_cmp_ps::<_CMP_EQ_OQ>(self.0, other.0) })
        }
        #[inline(always)]
        fn cmp_ge(self, other: Self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_cmp_ps::<_CMP_GE_OQ>(self.0, other.0) })
        }
        #[inline(always)]
        fn cmp_gt(self, other: Self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_cmp_ps::<_CMP_GT_OQ>(self.0, other.0) })
        }
        #[inline(always)]
        fn cmp_lt(self, other: Self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_cmp_ps::<_CMP_LT_OQ>(self.0, other.0) })
        }
        #[inline(always)]
        fn blend(self, t: Self, f: Self) -> Self {
            // SAFETY: see the module doc.
            Self(unsafe { _mm256_blendv_ps(f.0, t.0, self.0) })
        }
        #[inline(always)]
        fn count(self) -> u32 {
            // SAFETY: see the module doc.
            (unsafe { _mm256_movemask_ps(self.0) } as u32).count_ones()
        }
        /// Rounds `x log₂e` by the `1.5·2²³` shift, reduces by `n ln 2` in two parts, evaluates
        /// the Taylor series of `e^r` to degree 7 (`|r| ≤ ln 2 / 2`, last term below 1e-7
        /// relative) and builds `2^n` from the shifted value's bits; within 2 ulp of
        /// `f32::exp` on `[-80, 0]` (tested), where `2^n` stays a normal number.
        #[inline(always)]
        fn exp_nonpositive(self) -> Self {
            const SHIFT: f32 = 12_582_912.0;
            const SHIFT_BITS: i32 = 0x4B40_0000;
            const LN2_HI: f32 = 0.693_359_4;
            const LN2_LO: f32 = -2.121_944_4e-4;
            // SAFETY: see the module doc.
            unsafe {
                let x = self.0;
                let shifted = _mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), _mm256_set1_ps(SHIFT));
                let n = _mm256_sub_ps(shifted, _mm256_set1_ps(SHIFT));
                let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
                let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
                let mut p = _mm256_set1_ps(1.0 / 5040.0);
                for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5] {
                    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
                }
                let r2 = _mm256_mul_ps(r, r);
                let e_r = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
                let bits = _mm256_sub_epi32(_mm256_castps_si256(shifted), _mm256_set1_epi32(SHIFT_BITS - 127));
                let two_n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(bits));
                Self(_mm256_mul_ps(e_r, two_n))
            }
        }
        #[inline(always)]
        fn reduce_add(self) -> f32 {
            let mut lanes = [0.0f32; 8];
            self.store(&mut lanes, 0);
            let halves: [f32; 4] = std::array::from_fn(|k| lanes[k] + lanes[k + 4]);
            (halves[0] + halves[2]) + (halves[1] + halves[3])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `f` with AVX2 and FMA enabled (the caller checked the CPU has them).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
        f()
    }

    fn exp_within_two_ulp<L: Lanes>(exp: impl Fn(f32) -> f32) {
        let check = |x: f32| {
            let got = exp(x);
            let want = x.exp();
            let ulp = (i64::from(want.to_bits()) - i64::from(got.to_bits())).unsigned_abs();
            assert!(ulp <= 2, "exp({x}) = {got}, std says {want} ({ulp} ulp)");
        };
        // Negative floats: the bits grow as the value falls, from -0.0 to -80.
        for bits in ((-0.0f32).to_bits()..=(-80.0f32).to_bits()).step_by(1 << 11) {
            check(f32::from_bits(bits));
        }
        check(-80.0);
        check(0.0);
    }

    #[test]
    fn both_exponentials_are_within_two_ulp_of_std_on_their_range() {
        exp_within_two_ulp::<f32x4>(|x| f32x4::splat(x).exp_nonpositive().to_array()[0]);
        #[cfg(target_arch = "x86_64")]
        if let Simd::Avx2Fma(_) = Simd::detect() {
            // SAFETY: detected above.
            #[allow(unsafe_code)]
            unsafe {
                with_avx2(|| {
                    exp_within_two_ulp::<F32x8>(|x| {
                        let mut out = [0.0f32; 8];
                        F32x8::splat(x).exp_nonpositive().store(&mut out, 0);
                        out[0]
                    })
                })
            };
        }
    }

    /// The lane operations agree with their scalar meaning on both variants.
    fn lane_ops<L: Lanes>() {
        let n = L::WIDTH;
        let values: Vec<f32> = (0..n + 3).map(|k| k as f32 * 0.5 - 1.0).collect();
        let a = L::load(&values, 1);
        let b = L::splat(0.25);
        let mut out = vec![0.0f32; n];
        let check = |v: L, want: &dyn Fn(usize) -> f32, what: &str| {
            let mut got = vec![0.0f32; n];
            v.store(&mut got, 0);
            for (k, g) in got.iter().enumerate() {
                assert_eq!(*g, want(k), "{what} lane {k}");
            }
        };
        let x = |k: usize| values[k + 1];
        check(a + b, &|k| x(k) + 0.25, "add");
        check(a - b, &|k| x(k) - 0.25, "sub");
        check(a * b, &|k| x(k) * 0.25, "mul");
        check(a / b, &|k| x(k) / 0.25, "div");
        check(-a, &|k| -x(k), "neg");
        check(a.min(b), &|k| x(k).min(0.25), "min");
        check(a.max(b), &|k| x(k).max(0.25), "max");
        check(L::offsets(), &|k| k as f32, "offsets");
        let one = L::splat(1.0);
        let zero = L::splat(0.0);
        check(a.cmp_ge(b).blend(one, zero), &|k| f32::from(u8::from(x(k) >= 0.25)), "cmp_ge");
        check(a.cmp_gt(b).blend(one, zero), &|k| f32::from(u8::from(x(k) > 0.25)), "cmp_gt");
        check(a.cmp_lt(b).blend(one, zero), &|k| f32::from(u8::from(x(k) < 0.25)), "cmp_lt");
        check(a.cmp_eq(L::splat(0.0)).blend(one, zero), &|k| f32::from(u8::from(x(k) == 0.0)), "cmp_eq");
        check((a.cmp_ge(b) & !a.cmp_gt(b)).blend(one, zero), &|k| f32::from(u8::from(x(k) == 0.25)), "and not");
        assert_eq!(a.cmp_gt(b).count() as usize, (0..n).filter(|k| x(*k) > 0.25).count());
        assert!(a.cmp_gt(L::splat(100.0)).none() && a.cmp_lt(L::splat(100.0)).any());
        let sum: f32 = (0..n).map(x).sum();
        assert!((a.reduce_add() - sum).abs() < 1e-6);
        let mut acc = a;
        acc += b;
        acc.store(&mut out, 0);
        assert_eq!(out[0], x(0) + 0.25);
    }

    #[test]
    fn lane_operations_mean_what_they_say() {
        lane_ops::<f32x4>();
        #[cfg(target_arch = "x86_64")]
        if let Simd::Avx2Fma(_) = Simd::detect() {
            // SAFETY: detected above.
            #[allow(unsafe_code)]
            unsafe {
                with_avx2(lane_ops::<F32x8>)
            };
        }
    }
}
