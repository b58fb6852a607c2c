//! The generated code with which a subgroup GEMM's stores sum its output's per-row moments
//! (shaders/output_moments.wgsl): the convolution's forward (conv2d_subgroup.wgsl) and the
//! matmul a wide 1x1 convolution takes (matmul_subgroup.wgsl) leave them for the train-mode
//! BatchNorm that follows ([`super::conv2d::ChannelMoments`]).

use std::fmt::Write;

const COMP: [&str; 4] = ["x", "y", "z", "w"];

/// WGSL that sums, for each of a tile's `rows` rows, its accumulators `acc{r}_{j}` (`nb` vec4
/// column groups a lane; column (j, u) real where `ok(j, u)`) about the row's pivot (lane 0's
/// first column, a real output in every tile), and stores them with `moments_store`. The code
/// before it defines `tile`, `tiles` and `count` (the tile's real columns).
///
/// The rows' sums cross the lanes by a transposing butterfly: at each shuffle distance every
/// lane keeps half of the rows it holds and adds its partner's half of them, so that R rows
/// over L lanes take about R shuffles where R whole subgroup reductions would take R log L (on
/// lavapipe those were most of the cost: a 4 -> 8 channel 3x3 convolution 1.21x the plain
/// forward's time with them, 1.13x with the butterfly). A lane ends with the totals of R / L
/// rows, or with fewer rows than lanes shares one row's with the lanes that differ from it only
/// in the distances where nothing was left to halve; one of those stores it.
pub(crate) fn tile_sums(rows: u32, lanes: u32, nb: u32, ok: impl Fn(u32, u32) -> String) -> String {
    let mut out = String::new();
    for r in 0..rows {
        let _ = writeln!(out, "    let q{r} = subgroupBroadcast(stored(acc{r}_0.x), 0u);");
        let terms: Vec<String> = (0..nb)
            .flat_map(|j| (0..4).map(move |u| (j, u)))
            .map(|(j, u)| format!("moment({}, acc{r}_{j}.{}, q{r})", ok(j, u), COMP[u as usize]))
            .collect();
        let sum = if terms.is_empty() { "vec2<f32>(0.0)".to_string() } else { terms.join(" + ") };
        let _ = writeln!(out, "    let s{r} = {sum};");
    }
    let qs: Vec<String> = (0..rows).map(|r| format!("q{r}")).collect();
    let _ = writeln!(out, "    let qs = array<f32, {rows}>({});", qs.join(", "));
    // Zero rows up to a power of two, so that every halving is even and a lane's slots stay
    // consecutive rows (an odd count padded in the middle of the butterfly would leave a padding
    // slot standing for another lane's real row); the padding rows are never stored.
    let mut held: Vec<String> = (0..rows.next_power_of_two())
        .map(|r| if r < rows { format!("s{r}") } else { "vec2<f32>(0.0)".to_string() })
        .collect();
    let (mut offsets, mut shared) = (Vec::new(), 0u32);
    let mut distance = lanes / 2;
    let mut step = 0;
    while distance >= 1 {
        if held.len() >= 2 {
            let half = held.len() / 2;
            let _ = writeln!(out, "    let hi{step} = (lane & {distance}u) != 0u;");
            let mut next = Vec::with_capacity(half);
            for i in 0..half {
                let (a, b) = (&held[i], &held[i + half]);
                let _ = writeln!(
                    out,
                    "    let t{step}_{i} = select({a}, {b}, hi{step}) + subgroupShuffleXor(select({b}, {a}, hi{step}), {distance}u);"
                );
                next.push(format!("t{step}_{i}"));
            }
            offsets.push(format!("select(0u, {half}u, hi{step})"));
            held = next;
        } else {
            let v = &held[0];
            let _ = writeln!(out, "    let t{step}_0 = {v} + subgroupShuffleXor({v}, {distance}u);");
            held = vec![format!("t{step}_0")];
            shared |= distance;
        }
        distance /= 2;
        step += 1;
    }
    let first = if offsets.is_empty() { "0u".to_string() } else { offsets.join(" + ") };
    let _ = writeln!(out, "    let mrow = {first};");
    let _ = writeln!(out, "    if ((lane & {shared}u) == 0u) {{");
    for (j, v) in held.iter().enumerate() {
        let _ = writeln!(out, "        if (mrow + {j}u < {rows}u) {{");
        let _ = writeln!(
            out,
            "            moments_store(row0 + mrow + {j}u, tile, tiles, count, {v}, qs[mrow + {j}u]);"
        );
        out.push_str("        }\n");
    }
    out.push_str("    }\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Which row each lane's final value holds, by running the butterfly's bookkeeping on the
    /// host: every row lands in exactly one storing lane, for tiles of 4 to 32 rows on 8 or 16
    /// lanes, powers of two and counts between them (12 rows on 8 lanes once stored a padding
    /// slot's zeros over a real row).
    #[test]
    fn the_butterfly_leaves_every_row_with_one_storing_lane() {
        for lanes in [8u32, 16] {
            for rows in [4u32, 8, 12, 16, 20, 32] {
                let code = tile_sums(rows, lanes, 1, |_, _| "true".into());
                let shared = code
                    .lines()
                    .find_map(|l| l.trim().strip_prefix("if ((lane & "))
                    .and_then(|l| l.split('u').next())
                    .and_then(|v| v.parse::<u32>().ok())
                    .expect("the storing lanes' test");
                let halves: Vec<(u32, u32)> = code
                    .lines()
                    .filter_map(|l| l.trim().strip_prefix("let mrow = "))
                    .flat_map(|l| {
                        l.trim_end_matches(';').split(" + ").map(str::to_string).collect::<Vec<_>>()
                    })
                    .filter(|t| t.starts_with("select(0u, "))
                    .map(|t| {
                        let half: u32 = t["select(0u, ".len()..].split('u').next().unwrap().parse().unwrap();
                        let step: usize =
                            t.rsplit("hi").next().unwrap().trim_end_matches(')').parse().unwrap();
                        (half, step as u32)
                    })
                    .collect();
                let held = code.matches("qs[mrow + ").count() as u32;
                let mut seen = vec![0u32; rows as usize];
                for lane in (0..lanes).filter(|l| l & shared == 0) {
                    // Step k halves at distance lanes / 2^(k+1).
                    let base: u32 = halves
                        .iter()
                        .map(|&(half, step)| if lane & (lanes >> (step + 1)) != 0 { half } else { 0 })
                        .sum();
                    for j in 0..held {
                        if base + j < rows {
                            seen[(base + j) as usize] += 1;
                        }
                    }
                }
                assert!(seen.iter().all(|&n| n == 1), "{rows} rows on {lanes} lanes: {seen:?}");
            }
        }
    }
}
