// Shared part (spliced in at `// @part attention_rows`): the operands of the attention kernels
// that address Q, K, V, O and their gradients element by element (tiled, short), as S (f16 in
// the f16 variants). The subgroup kernel binds the same slots as vec4 rows.
@group(0) @binding(1) var<storage, read> q: array<S>;
@group(0) @binding(2) var<storage, read> k: array<S>;
@group(0) @binding(3) var<storage, read> v: array<S>;
@group(0) @binding(4) var<storage, read_write> o: array<S>;
@group(0) @binding(5) var<storage, read_write> lse: array<f32>;
@group(0) @binding(6) var<storage, read> d_o: array<S>;
@group(0) @binding(7) var<storage, read_write> delta: array<f32>;
@group(0) @binding(8) var<storage, read_write> dq: array<S>;
@group(0) @binding(9) var<storage, read_write> dk: array<S>;
@group(0) @binding(10) var<storage, read_write> dv: array<S>;
