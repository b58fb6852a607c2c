//! The pictures, host only (no adapter): each is a PNG of its stated size that is not blank,
//! drawn with the font compiled into the program; nothing to draw is an error, not a panic; and
//! the build pulls in no system font library.

use decisionnce::data::Clip;
use decisionnce::decisionnce::reward::Rewards;
use decisionnce::eval::{ClipCurves, ClipScore, Curve, CurveRole, Scores};
use decisionnce::plot::pictures::*;
use std::path::{Path, PathBuf};

fn dir() -> PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-plot-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A PNG of `size` with many colours and a real share of non-white pixels.
fn assert_picture(path: &Path, size: (u32, u32)) {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8();
    assert_eq!(img.dimensions(), size, "{}", path.display());
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    let inked = img.pixels().filter(|p| p.0 != [255, 255, 255]).count() as f64 / (size.0 * size.1) as f64;
    assert!(
        colours.len() > 20 && inked > 0.02,
        "{}: {} colours, {inked:.3} non-white",
        path.display(),
        colours.len()
    );
}

/// Scores of 8 clips over 4 instructions (2 clips each), 5 frames, made up on the host.
fn scores(curves: usize) -> Scores {
    let instructions: Vec<String> =
        ["open the drawer", "close the drawer", "lift the cup", "put down the cup"]
            .iter()
            .map(|s| s.to_string())
            .collect();
    let mut clips = Vec::new();
    let mut totals = Vec::new();
    for i in 0..8 {
        let own = i / 2;
        let similarity: Vec<f32> =
            (0..5).map(|t| 0.1 + 0.02 * t as f32 * if i % 3 == 0 { -1.0 } else { 1.0 }).collect();
        let row: Vec<f32> =
            (0..4).map(|k| if k == own { 0.08 } else { -0.02 * k as f32 + 0.01 * i as f32 }).collect();
        clips.push(ClipScore {
            clip: Clip {
                narration_id: format!("c{i}"),
                video_id: "v".into(),
                start_frame: 1 + 10 * i as u32,
                stop_frame: 10 + 10 * i as u32,
                instruction: own,
            },
            frames: (0..5).map(|t| 1 + 10 * i as u32 + 2 * t).collect(),
            pearson: decisionnce::eval::correlation_with_time(&similarity),
            spearman: decisionnce::eval::rank_correlation_with_time(&similarity),
            goal_pearson: 0.5,
            total: row[own],
            rank: decisionnce::eval::rank_of(&row, own),
            mirror: Some((instructions[own ^ 1].clone(), row[own ^ 1])),
            similarity,
        });
        totals.extend(row);
    }
    let curve = |role, k: usize, slope: f32| Curve {
        role,
        instruction: instructions[k].clone(),
        similarity: (0..5).map(|t| 0.2 + slope * t as f32).collect(),
    };
    let curves = (0..curves)
        .map(|c| ClipCurves {
            clip: c,
            curves: vec![
                curve(CurveRole::Own, 0, 0.03),
                curve(CurveRole::Mirror, 1, -0.02),
                curve(CurveRole::Other, 2, 0.005),
                curve(CurveRole::Other, 3, 0.0),
            ],
        })
        .collect();
    Scores {
        instructions,
        clips,
        totals,
        skipped: 0,
        first_frames: vec![0.5; 8 * 4],
        mean_language: vec![0.5; 4],
        dim: 4,
        curves,
        frames_per_clip: 5,
        seed: 0,
        mirror_text_cosines: Vec::new(),
    }
}

#[test]
fn every_picture_has_its_size_and_is_not_blank() {
    let d = dir().join("all");
    std::fs::create_dir_all(&d).unwrap();
    let written = evaluation_pictures(&d, &scores(4)).unwrap();
    assert_eq!(written.len(), 3);
    assert_picture(&d.join(REWARD_CURVES_PNG), curves_size(4));
    assert_eq!(curves_size(4), (1500, 840), "three panels a row");
    assert_picture(&d.join(HEATMAP_PNG), HEATMAP_SIZE);
    assert_picture(&d.join(HISTOGRAM_PNG), HISTOGRAM_SIZE);
    let rewards = Rewards { similarity: vec![0.1, 0.15, 0.12, 0.3], rewards: vec![0.05, -0.03, 0.18] };
    reward_sequence(&d.join("reward.png"), "open the drawer", &rewards).unwrap();
    assert_picture(&d.join("reward.png"), REWARD_SIZE);
    let steps: Vec<StepPoint> = (1..=50)
        .map(|s| StepPoint { step: s, loss: 4.0 / (s as f64).sqrt(), lr: 1e-3 * (s as f64 / 50.0) })
        .collect();
    training_curves(&d.join(LOSS_PNG), &steps).unwrap();
    assert_picture(&d.join(LOSS_PNG), TRAINING_SIZE);
    let report = scores(0).report();
    let history: Vec<(u64, _)> = (0..4).map(|i| (10 * i, report.clone())).collect();
    evaluation_history(&d.join(EVAL_PNG), &history).unwrap();
    assert_picture(&d.join(EVAL_PNG), TRAINING_SIZE);
    // No picture leaves its temporary behind.
    let names: Vec<String> =
        std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
}

#[test]
fn nothing_to_draw_is_an_error() {
    let d = dir();
    let e = training_curves(&d.join("empty.png"), &[]).unwrap_err().to_string();
    assert!(e.contains("no finite points"), "{e}");
    let nan = [StepPoint { step: 1, loss: f64::NAN, lr: f64::NAN }];
    assert!(training_curves(&d.join("nan.png"), &nan).is_err());
    let e = reward_curves(&d.join("none.png"), &scores(0)).unwrap_err().to_string();
    assert!(e.contains("no clip's curves"), "{e}");
    // Without kept curves the evaluation draws the other two pictures.
    assert_eq!(evaluation_pictures(&d, &scores(0)).unwrap().len(), 2);
    let e = decisionnce::plot::heatmap(&d.join("h.png"), (300, 300), "t", "x", "y", (2, 2), &[1.0], &[])
        .unwrap_err();
    assert!(e.to_string().contains("2 x 2"), "{e}");
    assert!(!d.join("empty.png").exists() && !d.join("h.png").exists());
}

#[test]
fn no_system_font_library_is_built() {
    // Text comes from the embedded font through ab_glyph; fontconfig, freetype or font-kit would
    // need system fonts (and Debian packages) that a fresh machine lacks.
    let lock = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.lock")).unwrap();
    let names: Vec<&str> =
        lock.lines().filter_map(|l| l.strip_prefix("name = \"")?.strip_suffix('"')).collect();
    assert!(names.contains(&"plotters") && names.contains(&"ab_glyph"), "the plotting crates are there");
    let bad: Vec<&&str> = names
        .iter()
        .filter(|n| n.contains("fontconfig") || n.contains("freetype") || n.starts_with("font-kit"))
        .collect();
    assert!(bad.is_empty(), "system font libraries in Cargo.lock: {bad:?}");
}
