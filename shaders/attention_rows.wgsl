// Shared part (spliced in at `// @part attention_rows`): the operands of the attention kernels,
// Q, K, V, O and their gradients as arrays of the including file's `Row`: S (f16 in the f16
// variants) where a kernel addresses them element by element (tiled), vec4<S> where it reads
// rows in fours (subgroup; short where the head dimension is a multiple of 4).
@group(0) @binding(1) var<storage, read> q: array<Row>;
@group(0) @binding(2) var<storage, read> k: array<Row>;
@group(0) @binding(3) var<storage, read> v: array<Row>;
@group(0) @binding(4) var<storage, read_write> o: array<Row>;
@group(0) @binding(5) var<storage, read_write> lse: array<f32>;
@group(0) @binding(6) var<storage, read> d_o: array<Row>;
@group(0) @binding(7) var<storage, read_write> delta: array<f32>;
@group(0) @binding(8) var<storage, read_write> dq: array<Row>;
@group(0) @binding(9) var<storage, read_write> dk: array<Row>;
@group(0) @binding(10) var<storage, read_write> dv: array<Row>;
