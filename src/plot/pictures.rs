//! The pictures the commands write: an evaluation's reward curves, total-reward heatmap and
//! correlation histogram (`eval`, and `train` after its held-out evaluation), one frame
//! sequence's rewards (`reward --plot`), and a run's loss, learning rate and held-out scores
//! (`train`'s `loss.png` and `eval.png`).

use super::{PALETTE, Panel, Series, shorten};
use crate::decisionnce::reward::Rewards;
use crate::error::{Error, Result};
use crate::eval::{CurveRole, EvalReport, Scores};
use std::path::{Path, PathBuf};

pub const REWARD_CURVES_PNG: &str = "reward_curves.png";
pub const HEATMAP_PNG: &str = "total_reward_heatmap.png";
pub const HISTOGRAM_PNG: &str = "correlation_histogram.png";
pub const LOSS_PNG: &str = "loss.png";
pub const EVAL_PNG: &str = "eval.png";

/// Panels per row of the reward curves.
pub const CURVE_COLUMNS: usize = 3;
/// One reward-curve panel's size.
pub const CURVE_PANEL: (u32, u32) = (500, 420);
pub const HEATMAP_SIZE: (u32, u32) = (1000, 900);
pub const HISTOGRAM_SIZE: (u32, u32) = (900, 520);
pub const REWARD_SIZE: (u32, u32) = (900, 500);
pub const TRAINING_SIZE: (u32, u32) = (900, 720);
/// The most instructions (columns) and clips (rows) the heatmap shows.
pub const HEATMAP_INSTRUCTIONS: usize = 60;
pub const HEATMAP_CLIPS: usize = 240;

/// The reward curves' picture size for `clips` panels.
pub fn curves_size(clips: usize) -> (u32, u32) {
    let columns = clips.clamp(1, CURVE_COLUMNS);
    let rows = clips.max(1).div_ceil(CURVE_COLUMNS);
    (CURVE_PANEL.0 * columns as u32, CURVE_PANEL.1 * rows as u32)
}

/// `c_t - c_first` against the frame's position: the zero-shot reward collected so far.
fn reward_so_far(similarity: &[f32]) -> Vec<(f64, f64)> {
    let first = similarity.first().copied().unwrap_or(0.0) as f64;
    similarity.iter().enumerate().map(|(t, &c)| (t as f64, c as f64 - first)).collect()
}

/// The kept clips' reward curves: for each, the reward so far for its own instruction, its twin
/// (when known) and two other instructions.
pub fn reward_curves(path: &Path, scores: &Scores) -> Result<()> {
    if scores.curves.is_empty() {
        return Err(Error::invalid("plot", format!("{}: no clip's curves were kept", path.display())));
    }
    let panels: Vec<Panel> = scores
        .curves
        .iter()
        .map(|kept| {
            let clip = &scores.clips[kept.clip].clip;
            let own = &scores.instructions[clip.instruction];
            let n = scores.clips[kept.clip].frames.len();
            let mut panel = Panel::new(
                format!("{}: {}", shorten(&clip.narration_id, 16), shorten(own, 34)),
                format!("frame (of {n}, evenly spaced over the clip)"),
                "reward so far, c_t - c_1",
            );
            panel.integer_x = true;
            let mut others = 0;
            for c in &kept.curves {
                let (role, color) = match c.role {
                    CurveRole::Own => ("own", PALETTE[0]),
                    CurveRole::Mirror => ("mirror", PALETTE[1]),
                    CurveRole::Other => {
                        others += 1;
                        ("other", PALETTE[1 + others])
                    }
                };
                let s = Series::new(
                    format!("{role}: {}", shorten(&c.instruction, 30)),
                    reward_so_far(&c.similarity),
                    color,
                );
                panel.series.push(if c.role == CurveRole::Other { s.dashed() } else { s });
            }
            panel
        })
        .collect();
    super::panels(path, curves_size(panels.len()), CURVE_COLUMNS, &panels)
}

/// Total reward of clips (rows, grouped by instruction) for instructions (columns, in the same
/// order), so a model that tells instructions apart shows a dark red diagonal of blocks.
pub fn total_reward_heatmap(path: &Path, scores: &Scores) -> Result<()> {
    // Columns: instructions in the order their first scored clip comes, at most HEATMAP_INSTRUCTIONS.
    let mut columns: Vec<usize> = Vec::new();
    for c in &scores.clips {
        if !columns.contains(&c.clip.instruction) && columns.len() < HEATMAP_INSTRUCTIONS {
            columns.push(c.clip.instruction);
        }
    }
    let per_group = (HEATMAP_CLIPS / columns.len().max(1)).max(1);
    let mut values = Vec::new();
    let mut blocks = Vec::new();
    let mut rows = 0;
    for (col, &instruction) in columns.iter().enumerate() {
        let members: Vec<usize> = (0..scores.clips.len())
            .filter(|&i| scores.clips[i].clip.instruction == instruction)
            .take(per_group)
            .collect();
        for &i in &members {
            let totals = scores.totals_of(i);
            values.extend(columns.iter().map(|&j| totals[j]));
        }
        blocks.push((rows, members.len(), col, 1));
        rows += members.len();
    }
    let shown = if columns.len() < scores.instructions.len() || rows < scores.clips.len() {
        format!(
            " ({rows} of {} clips, {} of {} instructions)",
            scores.clips.len(),
            columns.len(),
            scores.instructions.len()
        )
    } else {
        String::new()
    };
    super::heatmap(
        path,
        HEATMAP_SIZE,
        &format!("total reward c_last - c_first{shown}"),
        "instruction (in the order of the clips' groups)",
        "clip (grouped by its own instruction)",
        (rows, columns.len()),
        &values,
        &blocks,
    )
}

/// Histogram of the clips' correlations of c_t with t for their own instruction.
pub fn correlation_histogram(path: &Path, scores: &Scores) -> Result<()> {
    let pearson: Vec<f64> = scores.clips.iter().map(|c| c.pearson).collect();
    let spearman: Vec<f64> = scores.clips.iter().map(|c| c.spearman).collect();
    let r = scores.report();
    super::histogram(
        path,
        HISTOGRAM_SIZE,
        &format!(
            "corr(t, cos(phi(o_t), psi(own instruction))) over {} clips: mean Pearson {:+.3}, Spearman {:+.3}",
            r.clips, r.pearson, r.spearman
        ),
        "correlation",
        (-1.0, 1.0),
        20,
        &[("Pearson", &pearson), ("Spearman", &spearman)],
    )
}

/// Writes the three evaluation pictures into `dir` (the reward curves only when a pictured clip
/// could be scored); returns their paths.
pub fn evaluation_pictures(dir: &Path, scores: &Scores) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    type Draw = fn(&Path, &Scores) -> Result<()>;
    let draws: [(&str, Draw); 3] = [
        (REWARD_CURVES_PNG, reward_curves),
        (HEATMAP_PNG, total_reward_heatmap),
        (HISTOGRAM_PNG, correlation_histogram),
    ];
    for (name, draw) in draws {
        if name == REWARD_CURVES_PNG && scores.curves.is_empty() {
            // The clips chosen for curves were all skipped (too short or unreadable).
            continue;
        }
        let path = dir.join(name);
        draw(&path, scores)?;
        written.push(path);
    }
    Ok(written)
}

/// One frame sequence's zero-shot rewards for `instruction`: the reward so far and each step's.
pub fn reward_sequence(path: &Path, instruction: &str, rewards: &Rewards) -> Result<()> {
    let mut panel = Panel::new(
        format!("zero-shot reward for '{}': total {:+.4}", shorten(instruction, 50), rewards.total()),
        "frame",
        "reward",
    );
    panel.integer_x = true;
    panel.series.push(Series::new(
        "reward so far, c_t - c_1",
        reward_so_far(&rewards.similarity),
        PALETTE[0],
    ));
    let steps = rewards.rewards.iter().enumerate().map(|(t, &r)| ((t + 1) as f64, r as f64)).collect();
    panel.series.push(Series::new("step reward r_t (at frame t + 1)", steps, PALETTE[3]).dashed());
    super::panels(path, REWARD_SIZE, 1, &[panel])
}

/// One training step's logged values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepPoint {
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
}

/// The loss and the learning rate per step.
pub fn training_curves(path: &Path, steps: &[StepPoint]) -> Result<()> {
    let mut loss = Panel::new("training loss", "step", "loss");
    loss.integer_x = true;
    loss.series.push(Series::new("", steps.iter().map(|s| (s.step as f64, s.loss)).collect(), PALETTE[0]));
    let mut lr = Panel::new("learning rate", "step", "lr");
    lr.scientific = true;
    lr.integer_x = true;
    lr.series.push(Series::new("", steps.iter().map(|s| (s.step as f64, s.lr)).collect(), PALETTE[3]));
    super::panels(path, TRAINING_SIZE, 1, &[loss, lr])
}

/// Held-out scores against the training step (step 0: before training).
pub fn evaluation_history(path: &Path, history: &[(u64, EvalReport)]) -> Result<()> {
    let at = |f: &dyn Fn(&EvalReport) -> Option<f64>| -> Vec<(f64, f64)> {
        history.iter().filter_map(|(s, r)| f(r).map(|v| (*s as f64, v))).collect()
    };
    let clips = history.last().map_or(0, |(_, r)| r.clips);
    let mut corr =
        Panel::new(format!("held-out progress correlation ({clips} clips)"), "step", "mean corr(t, c_t)");
    corr.series.push(Series::new("Pearson", at(&|r| Some(r.pearson)), PALETTE[0]));
    corr.series.push(Series::new("Spearman", at(&|r| Some(r.spearman)), PALETTE[2]));
    let mut acc = Panel::new("held-out instruction discrimination", "step", "share of clips");
    acc.y_range = Some((0.0, 1.0));
    corr.integer_x = true;
    acc.integer_x = true;
    let mirror = at(&|r| r.mirror_accuracy);
    if !mirror.is_empty() {
        acc.series.push(Series::new("own beats its mirror", mirror, PALETTE[1]));
    }
    acc.series.push(Series::new("retrieval top-1", at(&|r| Some(r.top1)), PALETTE[3]));
    acc.series.push(Series::new("retrieval top-5", at(&|r| Some(r.top5)), PALETTE[4]));
    super::panels(path, TRAINING_SIZE, 1, &[corr, acc])
}
