// Casts between f32 and f16 storage (src/ops/cast.rs). One thread per 32-bit word of the f16
// side: two elements, so no two threads write the same word. The f16 side is read and written
// as raw bits (u32 pairs) and converted with integer arithmetic, rounding to nearest even, with
// subnormals kept and overflow to infinity: the same bits as the host's conversion (the `half`
// crate) on every adapter, SHADER_F16 or not, where WGSL leaves float conversion's rounding to
// the implementation.

struct Params {
    n: u32,   // elements
    row: u32, // threads per grid row (see gpu::grid_1d)
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src32: array<f32>;
@group(0) @binding(2) var<storage, read> src16: array<u32>;
@group(0) @binding(3) var<storage, read_write> dst16: array<u32>;
@group(0) @binding(4) var<storage, read_write> dst32: array<f32>;

fn linear(gid: vec3<u32>) -> u32 {
    return gid.x + gid.y * p.row;
}

// The bits of the f16 nearest the f32 with bits `x` (in the low 16 bits).
fn f16_bits(x: u32) -> u32 {
    let sign = (x >> 16u) & 0x8000u;
    let e = (x >> 23u) & 0xffu;
    let m = x & 0x7fffffu;
    if (e == 0xffu) {
        // Infinity stays infinity; NaN stays a quiet NaN with its top payload bits.
        return sign | 0x7c00u | select(0u, 0x200u | (m >> 13u), m != 0u);
    }
    let exp = i32(e) - 127;
    if (exp > 15) {
        return sign | 0x7c00u;
    }
    var h: u32;
    var rest: u32;
    var half: u32;
    if (exp >= -14) {
        // Normal: keep 10 of the 23 mantissa bits; a carry out of them bumps the exponent (to
        // infinity past 65504), which is what rounding there means.
        h = (u32(exp + 15) << 10u) | (m >> 13u);
        rest = m & 0x1fffu;
        half = 0x1000u;
    } else {
        // Subnormal in f16 (units of 2^-24), or zero below half the smallest one.
        if (exp < -25) {
            return sign;
        }
        let full = m | 0x800000u;
        let shift = u32(-(exp + 1));
        h = full >> shift;
        rest = full & ((1u << shift) - 1u);
        half = 1u << (shift - 1u);
    }
    if (rest > half || (rest == half && (h & 1u) == 1u)) {
        h = h + 1u;
    }
    return sign | h;
}

// The f32 bits of the f16 with bits `h` (exact).
fn f32_bits(h: u32) -> u32 {
    let sign = (h & 0x8000u) << 16u;
    let e = (h >> 10u) & 0x1fu;
    let m = h & 0x3ffu;
    if (e == 0x1fu) {
        return sign | 0x7f800000u | (m << 13u);
    }
    if (e == 0u) {
        if (m == 0u) {
            return sign;
        }
        // m * 2^-24 with its top bit at position t: 1.f * 2^(t - 24).
        let t = 31u - countLeadingZeros(m);
        return sign | ((t + 103u) << 23u) | ((m << (23u - t)) & 0x7fffffu);
    }
    return sign | ((e + 112u) << 23u) | (m << 13u);
}

@compute @workgroup_size(256)
fn to_f16(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = linear(gid);
    let i = 2u * w;
    if (i >= p.n) {
        return;
    }
    let lo = f16_bits(bitcast<u32>(src32[i]));
    var hi = 0u;
    if (i + 1u < p.n) {
        hi = f16_bits(bitcast<u32>(src32[i + 1u]));
    }
    dst16[w] = lo | (hi << 16u);
}

@compute @workgroup_size(256)
fn to_f32(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = linear(gid);
    let i = 2u * w;
    if (i >= p.n) {
        return;
    }
    let word = src16[w];
    dst32[i] = bitcast<f32>(f32_bits(word & 0xffffu));
    if (i + 1u < p.n) {
        dst32[i + 1u] = bitcast<f32>(f32_bits(word >> 16u));
    }
}
