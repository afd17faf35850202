//! A group of individuals stepped side by side: one f32 per lane. Every operation is a plain
//! loop over the lanes so that the compiler maps a group onto vector registers (AVX-512: one zmm,
//! AVX2: two ymm) and the kernel reads like the per-invocation WGSL it mirrors.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// Individuals per group: one 256-bit register. LLVM prefers 256-bit vectors even where AVX-512
/// exists, and a 16-wide group was split into halves joined by permutes.
pub const LANES: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(32))]
pub struct V(pub [f32; LANES]);

/// A per-lane condition as an all-ones / all-zeros bit mask: what a vector compare produces, so
/// compares, ands and selects stay in vector registers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct M(pub [u32; LANES]);

impl M {
    #[inline(always)]
    pub fn test(self, l: usize) -> bool {
        self.0[l] != 0
    }
}

macro_rules! lanewise {
    ($a:expr, $b:expr, |$x:ident, $y:ident| $body:expr) => {{
        let (a, b) = ($a, $b);
        let mut out = [0.0f32; LANES];
        for l in 0..LANES {
            let ($x, $y) = (a.0[l], b.0[l]);
            out[l] = $body;
        }
        V(out)
    }};
}

macro_rules! compare {
    ($a:expr, $b:expr, |$x:ident, $y:ident| $body:expr) => {{
        let (a, b) = ($a, $b);
        let mut out = [0u32; LANES];
        for l in 0..LANES {
            let ($x, $y) = (a.0[l], b.0[l]);
            out[l] = if $body { u32::MAX } else { 0 };
        }
        M(out)
    }};
}

impl V {
    #[inline(always)]
    pub fn splat(v: f32) -> V {
        V([v; LANES])
    }

    #[inline(always)]
    pub fn zero() -> V {
        V::splat(0.0)
    }

    #[inline(always)]
    pub fn abs(self) -> V {
        lanewise!(self, self, |x, _y| x.abs())
    }

    #[inline(always)]
    pub fn sqrt(self) -> V {
        lanewise!(self, self, |x, _y| x.sqrt())
    }

    /// Per-lane max. Like WGSL's, what it does with NaN is not relied on (the final cost check is),
    /// so it is the single instruction a compare-and-pick compiles to, not f32::max.
    #[inline(always)]
    pub fn max(self, o: V) -> V {
        lanewise!(self, o, |x, y| if x > y { x } else { y })
    }

    #[inline(always)]
    pub fn min(self, o: V) -> V {
        lanewise!(self, o, |x, y| if x < y { x } else { y })
    }

    #[inline(always)]
    pub fn lt(self, o: V) -> M {
        compare!(self, o, |x, y| x < y)
    }

    #[inline(always)]
    pub fn gt(self, o: V) -> M {
        compare!(self, o, |x, y| x > y)
    }

    #[inline(always)]
    pub fn le(self, o: V) -> M {
        compare!(self, o, |x, y| x <= y)
    }

    /// WGSL `select(f, t, cond)`: `t` where `cond`, else `f`.
    #[inline(always)]
    pub fn select(f: V, t: V, cond: M) -> V {
        let mut out = [0.0f32; LANES];
        for l in 0..LANES {
            let m = cond.0[l];
            out[l] = f32::from_bits((t.0[l].to_bits() & m) | (f.0[l].to_bits() & !m));
        }
        V(out)
    }
}

impl M {
    #[inline(always)]
    pub fn and(self, o: M) -> M {
        let mut out = [0u32; LANES];
        for l in 0..LANES {
            out[l] = self.0[l] & o.0[l];
        }
        M(out)
    }

    #[inline(always)]
    pub fn or(self, o: M) -> M {
        let mut out = [0u32; LANES];
        for l in 0..LANES {
            out[l] = self.0[l] | o.0[l];
        }
        M(out)
    }
}

impl Add for V {
    type Output = V;
    #[inline(always)]
    fn add(self, o: V) -> V {
        lanewise!(self, o, |x, y| x + y)
    }
}

impl Sub for V {
    type Output = V;
    #[inline(always)]
    fn sub(self, o: V) -> V {
        lanewise!(self, o, |x, y| x - y)
    }
}

impl Mul for V {
    type Output = V;
    #[inline(always)]
    fn mul(self, o: V) -> V {
        lanewise!(self, o, |x, y| x * y)
    }
}

impl Neg for V {
    type Output = V;
    #[inline(always)]
    fn neg(self) -> V {
        lanewise!(self, self, |x, _y| -x)
    }
}

impl Add<f32> for V {
    type Output = V;
    #[inline(always)]
    fn add(self, o: f32) -> V {
        self + V::splat(o)
    }
}

impl Sub<V> for f32 {
    type Output = V;
    #[inline(always)]
    fn sub(self, o: V) -> V {
        V::splat(self) - o
    }
}

impl Mul<V> for f32 {
    type Output = V;
    #[inline(always)]
    fn mul(self, o: V) -> V {
        V::splat(self) * o
    }
}

impl Div for V {
    type Output = V;
    #[inline(always)]
    fn div(self, o: V) -> V {
        lanewise!(self, o, |x, y| x / y)
    }
}
