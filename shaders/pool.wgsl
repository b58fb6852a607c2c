// @ENABLE
// Average pooling with kernel = stride = k over [planes = N*C, H, W] (CLIP's anti-aliased
// downsampling), floor mode: trailing rows and columns that do not fill a window are dropped,
// and their input gradient is zero.
//
// One thread per output window; the plane comes from the grid's y and z axes, so only the
// position inside the plane is divided per thread. The backward writes each window's k*k input
// gradients (windows do not overlap); the launcher zeroes the input gradient first when H or W
// is not a multiple of k, so the dropped edge gets zeros.

struct Params {
    planes: u32,
    h: u32,
    w: u32,
    oh: u32,
    ow: u32,
    k: u32,
    gy: u32,    // workgroups along y: plane = wg.y + wg.z * gy
    scale: f32, // 1 / (k * k)
}

// Storage of src and dst: f16 in the f16 variant; the window sums stay f32.
alias S = f32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<S>;
@group(0) @binding(2) var<storage, read_write> dst: array<S>;

struct Window {
    ok: bool,
    out: u32, // output index
    at: u32,  // index of the window's top-left input
}

fn window(wg: vec3<u32>, lid: u32) -> Window {
    let plane = wg.y + wg.z * p.gy;
    let s = wg.x * 64u + lid;
    let ok = plane < p.planes && s < p.oh * p.ow;
    let oy = s / p.ow;
    let ox = s - oy * p.ow;
    return Window(ok, plane * p.oh * p.ow + s, plane * p.h * p.w + oy * p.k * p.w + ox * p.k);
}

@compute @workgroup_size(64)
fn avgpool_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let win = window(wg, lid);
    if (!win.ok) {
        return;
    }
    var acc = 0.0;
    for (var a = 0u; a < p.k; a = a + 1u) {
        let row = win.at + a * p.w;
        for (var b = 0u; b < p.k; b = b + 1u) {
            acc = acc + f32(src[row + b]);
        }
    }
    dst[win.out] = S(acc * p.scale);
}

// src = dY [planes, oh, ow], dst = dX [planes, h, w].
@compute @workgroup_size(64)
fn avgpool_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let win = window(wg, lid);
    if (!win.ok) {
        return;
    }
    let g = S(f32(src[win.out]) * p.scale);
    for (var a = 0u; a < p.k; a = a + 1u) {
        let row = win.at + a * p.w;
        for (var b = 0u; b < p.k; b = b + 1u) {
            dst[row + b] = g;
        }
    }
}
