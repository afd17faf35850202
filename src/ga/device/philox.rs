//! Philox-4x32-10 (Salmon, Moraes, Dror and Shaw 2011, "Parallel random numbers: as easy as 1,
//! 2, 3", SC'11), the counter-based generator of the device GA: the 128-bit output is a function
//! of a 128-bit counter and a 64-bit key alone, so any individual's draws of any generation can
//! be made anywhere, in any order, with no state. `mul_wide` builds the 32 x 32 -> 64-bit product
//! from 16-bit halves exactly as shaders/ga.wgsl must (WGSL has no 64-bit integers), and the
//! tests check it against the native product and the generator against Random123's published
//! known-answer vectors.

/// The high and low words of a b, from 16-bit halves (the shader's form).
#[inline(always)]
pub fn mul_wide(a: u32, b: u32) -> (u32, u32) {
    let (a0, a1) = (a & 0xffff, a >> 16);
    let (b0, b1) = (b & 0xffff, b >> 16);
    let p00 = a0 * b0;
    let p01 = a0 * b1;
    let p10 = a1 * b0;
    let p11 = a1 * b1;
    let mid = (p00 >> 16) + (p01 & 0xffff) + (p10 & 0xffff);
    let hi = p11
        .wrapping_add(p01 >> 16)
        .wrapping_add(p10 >> 16)
        .wrapping_add(mid >> 16);
    let lo = (mid << 16) | (p00 & 0xffff);
    (hi, lo)
}

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// Philox-4x32 with 10 rounds.
#[inline(always)]
pub fn philox(ctr: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = ctr;
    let mut k = key;
    for _ in 0..10 {
        let (h0, l0) = mul_wide(M0, c[0]);
        let (h1, l1) = mul_wide(M1, c[2]);
        c = [h1 ^ c[1] ^ k[0], l1, h0 ^ c[3] ^ k[1], l0];
        k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
    }
    c
}
