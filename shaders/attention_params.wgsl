// Shared part (spliced in at `// @part attention_params`): the constants and the uniform of both
// attention kernel families. Mirrored by `Params` in src/ops/attention/mod.rs; the pipeline cache
// checks the sizes agree.

const LN2: f32 = 0.6931471805599453;
const LOG2E: f32 = 1.4426950408889634;
const MASKED: f32 = -1.0e30;

struct Params {
    bh: u32,
    lq: u32,
    lk: u32,
    d: u32,
    ny: u32,      // workgroups in y: the (batch, head) index is wg.y + wg.z * ny
    causal: u32,
    qscale: f32,  // log2(e) / sqrt(d)
    scale: f32,   // 1 / sqrt(d)
    rows: u32,    // attention_delta: BH * LQ
    row: u32,     // attention_delta: threads per grid row
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
