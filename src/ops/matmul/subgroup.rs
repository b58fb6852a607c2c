//! Generates the straight-line parts of shaders/matmul_subgroup.wgsl for one variant.
//!
//! The code is unrolled here rather than looped in WGSL so that every accumulator is a named
//! register and every subgroupBroadcast takes a literal lane, which is what the SIMD compilers of
//! CPU adapters turn into plain register shuffles.

// Generators index COMP by the lane number that also names the generated WGSL variables.
#![allow(clippy::needless_range_loop)]

use crate::dtype::Dtype;
use crate::gpu::{ShaderSource, Template};
use crate::ops::shader;
use std::fmt::Write;

/// One generated program: subgroup width, register blocking, operand layouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) struct SubgroupVariant {
    pub lanes: u32,
    /// vec4 registers of op(A) per lane: the tile has lanes * ra rows.
    pub ra: u32,
    /// vec4 column groups per lane: the tile has 4 * lanes * nb columns.
    pub nb: u32,
    pub trans_a: bool,
    pub trans_b: bool,
    /// op(A)'s contiguous dimension is a multiple of 4 (K, or M when transposed).
    pub a_vec: bool,
    /// op(B)'s contiguous dimension is a multiple of 4 (N, or K when transposed).
    pub b_vec: bool,
    /// The stores apply QuickGELU and keep the pre-activation (`super::with_epilogue`).
    pub gelu: bool,
    /// N is a multiple of 4: C's rows are stored as vec4s (`VECTOR_STORES`).
    pub c_vec: bool,
    /// Storage type of the operands and the result (`Template::storage`).
    pub dtype: Dtype,
    /// The stores also sum each row's moments over its column tile (shaders/output_moments.wgsl;
    /// one product per grid z).
    pub moments: bool,
}

const COMP: [&str; 4] = ["x", "y", "z", "w"];

/// The vec4 stores of C where N is a multiple of 4 (so a vec4 of a row is whole and aligned):
/// C bound a second time as vec4s at binding 6, which the entry point then uses instead of C's
/// scalar binding 3. The bias of a lane's four columns is loaded once per column group, before
/// the stores (`bias4`): on lavapipe a load under a uniform branch still costs its lane loop
/// when the branch is not taken, and in every store it took a small-K product's time from 2.5 to
/// 3.6 ms (128 x 32x256x4). Followed by one of the two `store4`s, which add it after alpha.
const VECTOR_C: &str = "@group(0) @binding(6) var<storage, read_write> c4: array<vec4<S>>;

fn bias4(col: u32) -> vec4<f32> {
    if ((p.flags & 1u) != 0u && col < p.n) {
        return vec4<f32>(f32(bias[col]), f32(bias[col + 1u]), f32(bias[col + 2u]), f32(bias[col + 3u]));
    }
    return vec4<f32>(0.0);
}
";

const VECTOR_STORE4: &str = "fn store4(c_off: u32, row: u32, col: u32, v: vec4<f32>, b4: vec4<f32>) {
    if (row < p.m && col < p.n) {
        c4[(c_off + row * p.n + col) >> 2u] = vec4<S>(p.alpha * v + b4);
    }
}
";

/// With QuickGELU, keeping the pre-activation at binding 7 (the vec4 view of the scalar
/// epilogue's binding 5).
fn vector_gelu_store4() -> String {
    let body = super::quick_gelu_store("pre4", "c4", "i", "vec4<S>", "vec4<f32>(0.0)");
    let body: String = body.lines().map(|l| format!("    {l}\n")).collect();
    format!(
        "@group(0) @binding(7) var<storage, read_write> pre4: array<vec4<S>>;

fn store4(c_off: u32, row: u32, col: u32, v: vec4<f32>, b4: vec4<f32>) {{
    if (row < p.m && col < p.n) {{
        let i = (c_off + row * p.n + col) >> 2u;
        let z = p.alpha * v + b4;
{body}    }}
}}
"
    )
}

impl SubgroupVariant {
    pub fn rows(&self) -> u32 {
        self.lanes * self.ra
    }
    pub fn cols(&self) -> u32 {
        4 * self.lanes * self.nb
    }
    /// The transposed-A vec4 layout holds 4 rows x 4 k per lane pair of quads.
    fn a_layout_t(&self) -> bool {
        self.trans_a && self.a_vec && self.lanes.is_multiple_of(4)
    }

    /// The program's name in the pipeline cache.
    pub fn key(&self) -> String {
        format!(
            "matmul_subgroup[l={} ra={} nb={} ta={} tb={} av={} bv={} gelu={}{}{}{}]",
            self.lanes,
            self.ra,
            self.nb,
            self.trans_a as u8,
            self.trans_b as u8,
            self.a_vec as u8,
            self.b_vec as u8,
            self.gelu as u8,
            if self.c_vec { " cv=1" } else { "" },
            if self.moments { " moments" } else { "" },
            super::dtype_key(self.dtype)
        )
    }

    /// shaders/matmul_subgroup.wgsl with this variant's constants and unrolled code.
    pub fn source(&self) -> ShaderSource {
        let (l, ra, nb) = (self.lanes, self.ra, self.nb);
        let mut declare = String::new();
        for r in 0..self.rows() {
            for j in 0..nb {
                let _ = writeln!(declare, "    var acc{r}_{j} = vec4<f32>(0.0);");
            }
        }
        let mut step = String::new();
        // op(A): lane-distributed vec4 registers av{q}.
        for q in 0..ra {
            if self.a_layout_t() {
                // Lane holds rows row0 + l*q + 4*(lane/4) .. +4 at k + lane % 4.
                let _ = writeln!(
                    step,
                    "        let kt{q} = k + lane % 4u;\n        var av{q} = a_vec4((a_off + min(kt{q}, p.k - 1u) * p.m + min(row0 + {}u + 4u * (lane / 4u), p.m - 4u)) >> 2u);\n        av{q} = select(vec4<f32>(0.0), av{q}, kt{q} < p.k);",
                    l * q
                );
            } else if !self.trans_a && self.a_vec {
                let _ = writeln!(
                    step,
                    "        let av{q} = a_vec4((a_off + min(row0 + lane + {}u, p.m - 1u) * p.k + k) >> 2u);",
                    l * q
                );
            } else {
                let _ = writeln!(step, "        var av{q} = vec4<f32>(0.0);");
                let _ = writeln!(
                    step,
                    "        {{\n            let row = min(row0 + lane + {}u, p.m - 1u);",
                    l * q
                );
                for t in 0..4 {
                    let idx = if self.trans_a {
                        format!("a_off + min(k + {t}u, p.k - 1u) * p.m + row")
                    } else {
                        format!("a_off + row * p.k + min(k + {t}u, p.k - 1u)")
                    };
                    let _ = writeln!(
                        step,
                        "            av{q}.{} = select(0.0, a_scalar({idx}), k + {t}u < p.k);",
                        COMP[t]
                    );
                }
                step.push_str("        }\n");
            }
        }
        // op(B): per column group j, four vec4 rows b{j}_{t} = op(B)[k + t, col .. col + 4].
        for j in 0..nb {
            let col = format!("col0 + {}u", 4 * l * j);
            if self.trans_b && self.b_vec {
                for u in 0..4 {
                    let _ = writeln!(
                        step,
                        "        let bt{j}_{u} = b_vec4((b_off + min({col} + {u}u, p.n - 1u) * p.k + k) >> 2u);"
                    );
                }
                for t in 0..4 {
                    let c = COMP[t];
                    let _ = writeln!(
                        step,
                        "        let b{j}_{t} = vec4<f32>(bt{j}_0.{c}, bt{j}_1.{c}, bt{j}_2.{c}, bt{j}_3.{c});"
                    );
                }
            } else if !self.trans_b && self.b_vec {
                for t in 0..4 {
                    let _ = writeln!(
                        step,
                        "        let b{j}_{t} = select(vec4<f32>(0.0), b_vec4((b_off + min(k + {t}u, p.k - 1u) * p.n + min({col}, p.n - 4u)) >> 2u), k + {t}u < p.k);"
                    );
                }
            } else {
                for t in 0..4 {
                    let _ = writeln!(step, "        var b{j}_{t} = vec4<f32>(0.0);");
                    for u in 0..4 {
                        let idx = if self.trans_b {
                            format!("b_off + min({col} + {u}u, p.n - 1u) * p.k + min(k + {t}u, p.k - 1u)")
                        } else {
                            format!("b_off + min(k + {t}u, p.k - 1u) * p.n + min({col} + {u}u, p.n - 1u)")
                        };
                        let _ = writeln!(
                            step,
                            "        b{j}_{t}.{} = select(0.0, b_scalar({idx}), k + {t}u < p.k);",
                            COMP[u]
                        );
                    }
                }
            }
        }
        // Broadcast each op(A) value from the lane that holds it and accumulate.
        for t in 0..4u32 {
            for r in 0..self.rows() {
                let (q, rr) = (r / l, r % l);
                let (src, comp) = if self.a_layout_t() { (t + 4 * (rr / 4), rr % 4) } else { (rr, t) };
                let _ = writeln!(
                    step,
                    "        let s{r}_{t} = vec4<f32>(subgroupBroadcast(av{q}.{}, {src}u));",
                    COMP[comp as usize]
                );
                for j in 0..nb {
                    let _ = writeln!(step, "        acc{r}_{j} = fma(s{r}_{t}, b{j}_{t}, acc{r}_{j});");
                }
            }
        }
        let mut store = String::new();
        if self.c_vec {
            for j in 0..nb {
                let _ = writeln!(store, "    let bias{j} = bias4(col0 + {}u);", 4 * l * j);
            }
        }
        for r in 0..self.rows() {
            for j in 0..nb {
                let col = format!("col0 + {}u", 4 * l * j);
                let bias = if self.c_vec { format!(", bias{j}") } else { String::new() };
                let _ = writeln!(store, "    store4(c_off, row0 + {r}u, {col}, acc{r}_{j}{bias});");
            }
        }
        if self.moments {
            store.push_str(
                "    let per_image = (p.n + COLS - 1u) / COLS;\n    let tile = wg.x + wg.z * per_image;\n    let tiles = per_image * p.batch;\n    let count = min(COLS, p.n - min(wg.x * COLS, p.n));\n",
            );
            let ok = |j: u32, u: u32| format!("col0 + {}u < p.n", 4 * l * j + u);
            store += &crate::ops::output_moments::tile_sums(self.rows(), l, nb, ok);
        }
        let mut t = Template::new(shader("matmul_subgroup"), self.key())
            .set_u32("LANES", l)
            .set_u32("ROWS", self.rows())
            .set_u32("COLS", self.cols())
            .fill("DECLARE", declare)
            .fill("STEP", step)
            .fill("STORE", store);
        if !self.moments {
            t = t.fill("MOMENTS", "");
        }
        if self.c_vec {
            let store4 = if self.gelu { vector_gelu_store4() } else { VECTOR_STORE4.to_string() };
            t = t.fill("STORE4", format!("{VECTOR_C}{store4}"));
        }
        super::with_epilogue(t, self.gelu).storage(self.dtype).build()
    }
}
