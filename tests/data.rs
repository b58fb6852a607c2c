//! The data side: annotation parsing, segment sampling, augmentation, the threaded loader, bad
//! data, synthetic videos and the `synth` / `data` commands. No GPU needed.

use decisionnce::data::annotations::{annotations_to_csv, split_records};
use decisionnce::data::augment::{contact_sheet, denormalize, random_resized_crop, resize_crop_normalize};
use decisionnce::data::synthetic::{Family, MemoryFrames, PixelBox};
use decisionnce::data::{
    Annotation, Augment, CLIP_MEAN, CLIP_STD, CropBox, Dataset, FrameSource, Loader, LoaderConfig,
    LoaderPosition, Sampler, SamplingMode, SynthConfig, SyntheticSet, frame_path, parse_annotations,
    read_annotations, sample_frames,
};
use image::RgbImage;
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A fresh folder under the system temp dir, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("decisionnce-test-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

const HEADER: &str = "narration_id,participant_id,video_id,narration_timestamp,start_timestamp,stop_timestamp,\
start_frame,stop_frame,narration,verb,verb_class,noun,noun_class,all_nouns,all_noun_classes";

// ---------------------------------------------------------------------------------------------
// Annotations

#[test]
fn csv_with_header_quotes_and_escaped_quotes() {
    let text = format!(
        "{HEADER}\n\
         P30_07_0,P30,P30_07,00:00:06.759,00:00:05.01,00:00:06.37,300,382,take kettle,take,0,kettle,44,['kettle'],[44]\n\
         P30_07_54,P30,P30_07,00:02:04.229,00:02:04.38,00:02:05.08,7462,7504,put filter in v60,put-in,5,filter,77,\"['filter', 'v60']\",\"[77, 50]\"\n\
         \n\
         P30_07_9,P30,P30_07,t,t,t,1,2,\"say \"\"hi\"\", then go\",say,1,hi,2,\"['a', 'b']\",\"[1, 2]\"\r\n"
    );
    let rows = parse_annotations(&text, "train.csv").unwrap();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[0].narration, "take kettle");
    assert_eq!((rows[0].start_frame, rows[0].stop_frame), (300, 382));
    assert_eq!(rows[1].all_nouns, "['filter', 'v60']");
    assert_eq!(rows[1].all_noun_classes, "[77, 50]");
    assert_eq!(rows[1].narration, "put filter in v60");
    assert_eq!(rows[2].narration, "say \"hi\", then go");
    assert_eq!(rows[2].all_noun_classes, "[1, 2]");
}

#[test]
fn csv_without_header_is_read_by_position() {
    let text = "P01_01_0,P01,P01_01,a,b,c,8,202,open door,open,3,door,8,['door'],[8]\n\
                P01_01_1,P01,P01_01,a,b,c,262,370,turn on light,turn-on,6,light,114,['light'],[114]";
    let rows = parse_annotations(text, "x.csv").unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1].video_id, "P01_01");
    assert_eq!(rows[1].narration, "turn on light");
    assert_eq!((rows[1].start_frame, rows[1].stop_frame), (262, 370));
}

#[test]
fn csv_header_columns_found_by_name_in_any_order() {
    let text = "video_id,narration,stop_frame,start_frame,extra\nV1,\"cut, then peel\",9,3,zzz\n";
    let rows = parse_annotations(text, "x.csv").unwrap();
    assert_eq!(rows[0].video_id, "V1");
    assert_eq!(rows[0].narration, "cut, then peel");
    assert_eq!((rows[0].start_frame, rows[0].stop_frame), (3, 9));
}

#[test]
fn csv_roundtrip_through_writer() {
    let rows = vec![
        Annotation {
            narration_id: "a_0".into(),
            video_id: "a".into(),
            start_frame: 1,
            stop_frame: 5,
            narration: "say \"x\", y".into(),
            all_nouns: "['p', 'q']".into(),
            ..Annotation::default()
        },
        Annotation {
            video_id: "b".into(),
            start_frame: 2,
            stop_frame: 2,
            narration: "go".into(),
            ..Default::default()
        },
    ];
    let text = annotations_to_csv(&rows);
    assert!(text.starts_with(HEADER));
    assert_eq!(parse_annotations(&text, "w.csv").unwrap(), rows);
}

fn err_text(r: decisionnce::Result<impl std::fmt::Debug>) -> String {
    r.expect_err("an error").to_string()
}

#[test]
fn csv_malformed_rows_name_file_and_line() {
    let good = "P01_01_0,P01,P01_01,a,b,c,8,202,open door,open,3,door,8,['door'],[8]";
    // Too few fields on line 3 (the header is line 1).
    let e = err_text(parse_annotations(&format!("{HEADER}\n{good}\nP01_01_1,P01,P01_01,8,9\n"), "bad.csv"));
    assert!(e.contains("bad.csv line 3") && e.contains("expected 15 fields, found 5"), "{e}");
    // A frame number that is not one.
    let e = err_text(parse_annotations(&format!("{good}\n{}", good.replace(",8,202,", ",x8,202,")), "f.csv"));
    assert!(e.contains("f.csv line 2") && e.contains("start_frame 'x8'"), "{e}");
    // stop before start.
    let e = err_text(parse_annotations(&good.replace(",8,202,", ",300,202,"), "s.csv"));
    assert!(e.contains("s.csv line 1") && e.contains("stop_frame 202 comes before start_frame 300"), "{e}");
    // Frame 0 (frames are 1-based).
    let e = err_text(parse_annotations(&good.replace(",8,202,", ",0,202,"), "z.csv"));
    assert!(e.contains("z.csv line 1") && e.contains("numbered from 1"), "{e}");
    // A quote that never closes: reported at the line its record starts on.
    let e = err_text(parse_annotations(&format!("{good}\n{good}\nP,P,V,a,b,c,1,2,\"open,x\n\n"), "q.csv"));
    assert!(e.contains("q.csv line 3") && e.contains("never closed"), "{e}");
    // Text after a closing quote.
    let e = err_text(parse_annotations("V,P,V,a,b,c,1,2,\"open\"x,v,1,n,2,a,b", "t.csv"));
    assert!(e.contains("t.csv line 1") && e.contains("after the closing quote"), "{e}");
    // A video id that would leave the data root.
    let e = err_text(parse_annotations(&good.replace("P01,P01_01,", "P01,../up,"), "p.csv"));
    assert!(e.contains("p.csv line 1") && e.contains("not a folder name"), "{e}");
    // A header without a needed column.
    let e = err_text(parse_annotations("narration_id,video_id,start_frame\nx,y,1\n", "h.csv"));
    assert!(e.contains("h.csv line 1") && e.contains("'stop_frame'"), "{e}");
}

#[test]
fn csv_records_keep_their_start_lines() {
    let recs = split_records("a,b\n\"x\ny\",c\n\nd,e\n", "m.csv").unwrap();
    let lines: Vec<usize> = recs.iter().map(|r| r.0).collect();
    assert_eq!(lines, vec![1, 2, 5]);
    assert_eq!(recs[1].1, vec!["x\ny".to_string(), "c".to_string()]);
}

// ---------------------------------------------------------------------------------------------
// Grouping and sampling

/// A dataset over tiny in-memory videos: `clips` lists (video, start, stop, narration).
fn memory_dataset(clips: &[(&str, u32, u32, &str)], frames: u32, size: u32) -> Dataset {
    let mut videos = std::collections::HashMap::new();
    for (v, ..) in clips {
        let fr: Vec<Arc<RgbImage>> = (0..frames)
            .map(|k| Arc::new(RgbImage::from_pixel(size, size, image::Rgb([(k * 7 % 256) as u8, 100, 50]))))
            .collect();
        videos.insert(v.to_string(), fr);
    }
    let rows: Vec<Annotation> = clips
        .iter()
        .enumerate()
        .map(|(i, (v, a, b, n))| Annotation {
            narration_id: format!("{v}_{i}"),
            video_id: v.to_string(),
            start_frame: *a,
            stop_frame: *b,
            narration: n.to_string(),
            ..Default::default()
        })
        .collect();
    Dataset::from_annotations("memory", &rows, Arc::new(MemoryFrames { videos })).unwrap()
}

#[test]
fn clips_grouped_by_instruction_in_first_appearance_order() {
    let d = memory_dataset(
        &[
            ("a", 1, 5, "open door"),
            ("b", 2, 9, "close door"),
            ("a", 6, 9, "open door"),
            ("c", 1, 3, "wash cup"),
        ],
        10,
        8,
    );
    let texts: Vec<&str> = d.instructions().iter().map(|i| i.text.as_str()).collect();
    assert_eq!(texts, vec!["open door", "close door", "wash cup"]);
    assert_eq!(d.instructions()[0].clips, vec![0, 2]);
    assert_eq!(d.clips()[2].instruction, 0);
    // Rows built in code get the same frame-range checks as parsed ones.
    let bad = Annotation {
        narration_id: "x_1".into(),
        video_id: "a".into(),
        start_frame: 5,
        stop_frame: 4,
        narration: "n".into(),
        ..Default::default()
    };
    let e = err_text(Dataset::from_annotations(
        "rows",
        &[bad],
        Arc::new(MemoryFrames { videos: Default::default() }),
    ));
    assert!(e.contains("row 1 ('x_1') has frames 5..=4"), "{e}");
}

#[test]
fn batches_hold_distinct_instructions_and_an_epoch_uses_each_once() {
    let s = Sampler::new(23, 5, 2, SamplingMode::Official, 7).unwrap();
    assert_eq!(s.batches_per_epoch(), 4);
    for epoch in 0..3 {
        let order = s.epoch_order(epoch);
        let mut seen = HashSet::new();
        for b in 0..s.batches_per_epoch() {
            let batch = s.batch_of(&order, b);
            let set: HashSet<u32> = batch.iter().copied().collect();
            assert_eq!(set.len(), 5, "duplicate instruction in batch {b} of epoch {epoch}");
            for i in batch {
                assert!(seen.insert(*i), "instruction {i} twice in epoch {epoch}");
            }
        }
        assert_eq!(seen.len(), 20);
    }
    assert_ne!(s.epoch_order(0), s.epoch_order(1), "epochs are shuffled afresh");
    assert_eq!(s.epoch_order(2), Sampler::new(23, 5, 2, SamplingMode::Official, 7).unwrap().epoch_order(2));
}

#[test]
fn sampled_frames_lie_in_the_clip_in_order() {
    let mut rng = StdRng::seed_from_u64(3);
    for (start, stop) in [(1u32, 1u32), (5, 6), (10, 12), (100, 400), (7, 40)] {
        for count in [1usize, 2, 3, 4, 8] {
            for _ in 0..200 {
                for mode in [SamplingMode::Official, SamplingMode::Paper] {
                    let f = sample_frames(mode, start, stop, count, &mut rng);
                    assert_eq!(f.len(), count);
                    assert!(
                        f.iter().all(|&x| x >= start && x <= stop),
                        "{mode} {f:?} outside {start}..={stop}"
                    );
                    let len = (stop - start + 1) as usize;
                    if len >= count {
                        assert!(f.windows(2).all(|w| w[0] < w[1]), "{mode}: {f:?} not strictly increasing");
                    } else {
                        assert!(f.windows(2).all(|w| w[0] <= w[1]), "{mode}: {f:?} not sorted");
                        let distinct: HashSet<_> = f.iter().collect();
                        assert_eq!(distinct.len(), len, "a short clip gives every frame");
                    }
                }
            }
        }
    }
}

/// Checks observed counts against probabilities with a 5-sigma binomial band per bin.
fn assert_distribution(what: &str, counts: &[u64], probs: &[f64], draws: u64) {
    let total: f64 = probs.iter().sum();
    assert!((total - 1.0).abs() < 1e-9, "{what}: probabilities sum to {total}");
    for (t, (&c, &p)) in counts.iter().zip(probs).enumerate() {
        let expect = p * draws as f64;
        let sigma = (draws as f64 * p * (1.0 - p)).sqrt().max(1.0);
        assert!(
            (c as f64 - expect).abs() < 5.0 * sigma,
            "{what}: frame {} drawn {c} times, formula says {expect:.0} (sigma {sigma:.0})",
            t + 1
        );
    }
}

#[test]
fn paper_goal_frame_distribution_matches_the_appendix_formula() {
    // Appendix: P(o_t is goal) = (1/h) sum_{i<t} 1/(h-i). The start o_h has no following frame,
    // so a draw always starts in 1..h-1 and the formula's total (h-1)/h is renormalised to 1.
    let h = 9u32;
    let draws = 200_000u64;
    let mut rng = StdRng::seed_from_u64(11);
    let mut counts = vec![0u64; h as usize];
    for _ in 0..draws {
        let f = sample_frames(SamplingMode::Paper, 1, h, 2, &mut rng);
        counts[(f[1] - 1) as usize] += 1;
    }
    let hf = h as f64;
    let probs: Vec<f64> = (1..=h)
        .map(|t| (1..t).map(|i| 1.0 / (hf - i as f64)).sum::<f64>() / hf)
        .map(|p| p * hf / (hf - 1.0))
        .collect();
    assert_eq!(counts[0], 0, "frame 1 is never a goal");
    assert_distribution("paper", &counts, &probs, draws);
    // And it grows with t, as the appendix says.
    assert!(probs.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn official_goal_frame_distribution_is_the_max_of_two_distinct() {
    // Two distinct frames uniformly, sorted: P(goal = t) = (t - 1) / C(h, 2).
    let (start, h) = (20u32, 7u32);
    let draws = 200_000u64;
    let mut rng = StdRng::seed_from_u64(12);
    let mut counts = vec![0u64; h as usize];
    let mut starts = vec![0u64; h as usize];
    for _ in 0..draws {
        let f = sample_frames(SamplingMode::Official, start, start + h - 1, 2, &mut rng);
        counts[(f[1] - start) as usize] += 1;
        starts[(f[0] - start) as usize] += 1;
    }
    let pairs = (h * (h - 1) / 2) as f64;
    let probs: Vec<f64> = (1..=h).map(|t| (t - 1) as f64 / pairs).collect();
    assert_distribution("official goal", &counts, &probs, draws);
    let start_probs: Vec<f64> = (1..=h).map(|t| (h - t) as f64 / pairs).collect();
    assert_distribution("official start", &starts, &start_probs, draws);
}

// ---------------------------------------------------------------------------------------------
// Augmentation

/// Pixels that encode their own coordinates: R = 2x, G = 2y, B = `b` (kept at or under 127 so
/// brightness 1.5 never clips).
fn coordinate_image(w: u32, h: u32, b: u8) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| image::Rgb([(2 * x) as u8, (2 * y) as u8, b]))
}

/// Normalised planar -> [0, 1] values.
fn unnormalise(chw: &[f32], res: usize) -> Vec<[f32; 3]> {
    let plane = res * res;
    (0..plane).map(|i| std::array::from_fn(|c| chw[c * plane + i] * CLIP_STD[c] + CLIP_MEAN[c])).collect()
}

#[test]
fn one_crop_is_shared_by_the_frames_of_a_segment() {
    let (w, h) = (60u32, 50u32);
    let frames = [coordinate_image(w, h, 20), coordinate_image(w, h, 90), coordinate_image(w, h, 60)];
    let refs: Vec<&RgbImage> = frames.iter().collect();
    let aug = Augment::with_resolution(16);
    let mut rng = StdRng::seed_from_u64(5);
    let mut crops = HashSet::new();
    for _ in 0..20 {
        let params = aug.draw(w, h, 3, &mut rng);
        crops.insert((params.crop.x, params.crop.y, params.crop.w, params.crop.h));
        let mut out = vec![0.0f32; 3 * aug.frame_len()];
        aug.apply(&refs, &params, &mut out);
        let px: Vec<Vec<[f32; 3]>> =
            (0..3).map(|k| unnormalise(&out[k * aug.frame_len()..][..aug.frame_len()], 16)).collect();
        for i in 0..256 {
            // Undo each frame's brightness: the coordinates seen must agree across frames.
            let a = px[0][i].map(|v| v / params.brightness[0]);
            for (k, frame_px) in px.iter().enumerate().skip(1) {
                let b = frame_px[i].map(|v| v / params.brightness[k]);
                assert!(
                    (a[0] - b[0]).abs() < 2e-3 && (a[1] - b[1]).abs() < 2e-3,
                    "pixel {i}: {a:?} vs {b:?}"
                );
            }
            // And they are the crop's: the centre of output pixel (ox, oy) maps into the crop.
            let (ox, oy) = ((i % 16) as f32, (i / 16) as f32);
            let c = params.crop;
            let sx = c.x as f32 + (ox + 0.5) * c.w as f32 / 16.0 - 0.5;
            let sy = c.y as f32 + (oy + 0.5) * c.h as f32 / 16.0 - 0.5;
            let (gx, gy) = (a[0] * 255.0 / 2.0, a[1] * 255.0 / 2.0);
            let tol = 0.75 + (c.w as f32 / 16.0).max(1.0) * 0.5;
            assert!(
                (gx - sx).abs() <= tol && (gy - sy).abs() <= tol,
                "pixel {i}: sees ({gx}, {gy}), crop centre ({sx}, {sy})"
            );
        }
        // Blue differs by frame content only.
        assert!(px[0][0][2] < px[1][0][2] / params.brightness[1] * params.brightness[0] + 1.0);
    }
    assert!(crops.len() > 15, "crops are drawn afresh per segment");
}

#[test]
fn random_resized_crop_stays_in_bounds_and_ranges() {
    let mut rng = StdRng::seed_from_u64(9);
    for (w, h) in [(456u32, 256u32), (64, 64), (3, 200), (1, 1), (17, 5)] {
        for _ in 0..500 {
            let c = random_resized_crop(w, h, (0.2, 1.0), (0.75, 4.0 / 3.0), &mut rng);
            assert!(c.w >= 1 && c.h >= 1 && c.x + c.w <= w && c.y + c.h <= h, "{c:?} in {w}x{h}");
            if w >= 32 && h >= 32 {
                let frac = (c.w * c.h) as f64 / (w * h) as f64;
                let ratio = c.w as f64 / c.h as f64;
                assert!((0.18..=1.0).contains(&frac), "area fraction {frac}");
                assert!((0.7..=1.4).contains(&ratio), "ratio {ratio}");
            }
        }
    }
}

#[test]
fn output_is_clip_normalised_planar_rgb() {
    let img = RgbImage::from_pixel(40, 30, image::Rgb([200, 100, 30]));
    let mut out = vec![0.0f32; 3 * 8 * 8];
    resize_crop_normalize(&img, CropBox { x: 3, y: 4, w: 20, h: 11 }, 1.2, 8, &mut out);
    for (c, v) in [200.0f32, 100.0, 30.0].iter().enumerate() {
        let want = ((v / 255.0 * 1.2).min(1.0) - CLIP_MEAN[c]) / CLIP_STD[c];
        for &o in &out[c * 64..(c + 1) * 64] {
            assert!((o - want).abs() < 1e-5, "channel {c}: {o} vs {want}");
        }
    }
    // Brightness clips at 1 before filtering, as ColorJitter on the frame does.
    resize_crop_normalize(&img, CropBox::full(40, 30), 1.5, 8, &mut out);
    assert!((out[0] - (1.0 - CLIP_MEAN[0]) / CLIP_STD[0]).abs() < 1e-5);
    // De-normalising gives the pixels back.
    resize_crop_normalize(&img, CropBox::full(40, 30), 1.0, 8, &mut out);
    let back = denormalize(&out, 8);
    assert_eq!(back.get_pixel(3, 3).0, [200, 100, 30]);
    let sheet = contact_sheet(&[out.clone(), out].concat(), 2, 8);
    assert_eq!(sheet.dimensions(), (8 * 2 + 4, 8));
}

/// The image `scripts/augment_fixture.py` crops.
fn fixture_image(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            ((x * 7 + y * 3) % 256) as u8,
            ((x * x + 5 * y) % 256) as u8,
            ((11 * x * y + 40) % 256) as u8,
        ])
    })
}

#[test]
fn resized_crop_matches_torchvision_antialiased_bilinear() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/augment_torchvision.json"
    ))
    .unwrap();
    let fx: serde_json::Value = serde_json::from_str(&text).unwrap();
    let img = fixture_image(fx["width"].as_u64().unwrap() as u32, fx["height"].as_u64().unwrap() as u32);
    let cases = fx["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 6);
    for c in cases {
        let g = |k: &str| c[k].as_u64().unwrap() as u32;
        let crop = CropBox { x: g("x"), y: g("y"), w: g("w"), h: g("h") };
        let res = g("res") as usize;
        let b = c["brightness"].as_f64().unwrap() as f32;
        let mut out = vec![0.0f32; 3 * res * res];
        resize_crop_normalize(&img, crop, b, res, &mut out);
        let plane = res * res;
        let want: Vec<f32> =
            c["values"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
        for (i, w) in want.iter().enumerate() {
            let ch = i / plane;
            let got = out[i] * CLIP_STD[ch] + CLIP_MEAN[ch];
            assert!(
                (got - w).abs() < 2e-4,
                "crop {crop:?} res {res} b {b}: value {i} is {got}, torchvision {w}"
            );
        }
    }
}

#[test]
fn downscaling_averages_instead_of_aliasing() {
    // A one-pixel checkerboard shrunk 8x is mid-grey everywhere with antialiasing.
    let img =
        RgbImage::from_fn(
            64,
            64,
            |x, y| if (x + y) % 2 == 0 { image::Rgb([255; 3]) } else { image::Rgb([0; 3]) },
        );
    let mut out = vec![0.0f32; 3 * 8 * 8];
    resize_crop_normalize(&img, CropBox::full(64, 64), 1.0, 8, &mut out);
    for v in unnormalise(&out, 8) {
        assert!((v[0] - 0.5).abs() < 0.03, "{v:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Loader

fn small_synthetic(videos: usize) -> Arc<Dataset> {
    Arc::new(Dataset::synthetic(&SynthConfig { videos, frames: 8, size: 32, seed: 4 }).unwrap())
}

fn loader_cfg(threads: usize, batch: usize, seed: u64) -> LoaderConfig {
    LoaderConfig {
        batch_size: batch,
        frames: 3,
        mode: SamplingMode::Paper,
        augment: Augment::with_resolution(12),
        threads,
        prefetch: 2,
        seed,
        pairs: Vec::new(),
        neighbours: Vec::new(),
        rows: None,
    }
}

#[test]
fn loader_batches_have_the_upload_shape_and_distinct_instructions() {
    let data = small_synthetic(20);
    let mut loader = Loader::new(data.clone(), loader_cfg(2, 6, 1)).unwrap();
    assert_eq!(loader.batches_per_epoch(), 3);
    for _ in 0..4 {
        let b = loader.next_batch().unwrap();
        assert_eq!(b.shape, [6, 3, 3, 12, 12]);
        assert_eq!(b.pixels.len(), 6 * 3 * 3 * 12 * 12);
        assert!(b.pixels.iter().all(|v| v.is_finite()));
        let distinct: HashSet<_> = b.instructions.iter().collect();
        assert_eq!(distinct.len(), 6);
        for j in 0..6 {
            let clip = &data.clips()[b.clips[j]];
            assert_eq!(clip.instruction, b.instructions[j]);
            assert_eq!(data.instructions()[b.instructions[j]].text, b.texts[j]);
            assert!(b.frames[j].windows(2).all(|w| w[0] < w[1]));
            assert!(b.frames[j].iter().all(|&f| f >= clip.start_frame && f <= clip.stop_frame));
        }
    }
}

#[test]
fn loader_with_mirror_pairs_puts_each_twin_in_its_pair_s_batch() {
    let data = small_synthetic(24);
    let texts: Vec<&str> = data.instructions().iter().map(|i| i.text.as_str()).collect();
    let mirrors = decisionnce::eval::Mirrors::synthetic(&texts).unwrap();
    let pairs = mirrors.index_pairs(&texts);
    assert_eq!(pairs.len(), 12, "24 synthetic videos are 12 mirrored pairs");
    let cfg = LoaderConfig { pairs, ..loader_cfg(2, 6, 9) };
    let mut loader = Loader::new(data.clone(), cfg).unwrap();
    for _ in 0..8 {
        let b = loader.next_batch().unwrap();
        for t in &b.texts {
            let twin = mirrors.of(t).unwrap();
            assert!(b.texts.iter().any(|u| u == twin), "'{t}' without '{twin}' in {:?}", b.texts);
        }
    }
    // A pair naming an instruction the dataset lacks is refused.
    let bad = LoaderConfig { pairs: vec![[0, 99]], ..loader_cfg(2, 6, 9) };
    assert!(Loader::new(data, bad).is_err());
}

/// With `neighbours` from the instructions' texts, a batch of the synthetic grammar is filled with
/// colour siblings of the same task (instructions one word apart) instead of a spread of tasks.
#[test]
fn loader_with_one_word_neighbours_packs_near_duplicates_together() {
    let data = small_synthetic(120);
    let texts: Vec<&str> = data.instructions().iter().map(|i| i.text.as_str()).collect();
    let neighbours = decisionnce::data::sampling::one_word_neighbours(&texts);
    let colours = decisionnce::data::synthetic::COLOURS.map(|(c, _)| c);
    let task = |t: &str| t.split_whitespace().filter(|w| !colours.contains(w)).collect::<Vec<_>>().join(" ");
    let tasks = |b: &[String]| b.iter().map(|t| task(t)).collect::<HashSet<_>>().len();
    let (mut hard, mut plain) = (0, 0);
    let mut hard_loader =
        Loader::new(data.clone(), LoaderConfig { neighbours, ..loader_cfg(2, 12, 9) }).unwrap();
    let mut plain_loader = Loader::new(data.clone(), loader_cfg(2, 12, 9)).unwrap();
    for _ in 0..10 {
        hard += tasks(&hard_loader.next_batch().unwrap().texts);
        plain += tasks(&plain_loader.next_batch().unwrap().texts);
    }
    assert!(hard * 2 < plain, "tasks per batch: {hard} clustered against {plain} shuffled, in 10 batches");
    let bad = LoaderConfig { neighbours: vec![vec![999]; texts.len()], ..loader_cfg(2, 12, 9) };
    assert!(Loader::new(data, bad).is_err());
}

/// Each rank's loader builds only its share of every batch (`LoaderConfig::rows`), and the
/// shares put together, in rank order, are the batches of one loader: across an epoch boundary,
/// with any thread count, and resumed from a position. A share outside the batch is refused.
#[test]
fn loader_shares_make_up_the_whole_batches() {
    let data = small_synthetic(20);
    let mut whole = Loader::new(data.clone(), loader_cfg(2, 6, 3)).unwrap();
    let shares = [0..2, 2..3, 3..6];
    let mut parts: Vec<Loader> = shares
        .iter()
        .enumerate()
        .map(|(i, r)| {
            Loader::new(data.clone(), LoaderConfig { rows: Some(r.clone()), ..loader_cfg(i + 1, 6, 3) })
                .unwrap()
        })
        .collect();
    for _ in 0..5 {
        let w = whole.next_batch().unwrap();
        let got: Vec<_> = parts.iter_mut().map(|l| l.next_batch().unwrap()).collect();
        for (r, b) in shares.iter().zip(&got) {
            assert_eq!(b.shape, [r.len(), 3, 3, 12, 12]);
            assert_eq!((b.epoch, b.index), (w.epoch, w.index));
            assert_eq!(b.texts, w.texts[r.clone()]);
            assert_eq!(b.clips, w.clips[r.clone()]);
            assert_eq!(b.frames, w.frames[r.clone()]);
        }
        let pixels: Vec<f32> = got.iter().flat_map(|b| b.pixels.iter().copied()).collect();
        assert!(pixels == w.pixels, "the shares' pixels are not the batch's");
    }
    let pos = whole.position();
    assert_eq!(parts[1].position(), pos);
    let mut resumed =
        Loader::resume(data.clone(), LoaderConfig { rows: Some(2..3), ..loader_cfg(1, 6, 3) }, pos).unwrap();
    let w = whole.next_batch().unwrap();
    assert_eq!(resumed.next_batch().unwrap().texts, w.texts[2..3]);
    for bad in [3..3, 4..7] {
        let err = Loader::new(data.clone(), LoaderConfig { rows: Some(bad.clone()), ..loader_cfg(1, 6, 3) });
        assert!(err.is_err(), "{bad:?} was accepted");
    }
}

#[test]
fn loader_is_deterministic_across_thread_counts() {
    let data = small_synthetic(24);
    let take = |threads: usize| -> Vec<decisionnce::data::Batch> {
        let mut l = Loader::new(data.clone(), loader_cfg(threads, 4, 77)).unwrap();
        (0..8).map(|_| l.next_batch().unwrap()).collect()
    };
    let one = take(1);
    let three = take(3);
    assert_eq!(one.len(), 8);
    for (a, b) in one.iter().zip(&three) {
        assert_eq!((a.epoch, a.index), (b.epoch, b.index));
        assert!(a == b, "batch {} of epoch {} differs between 1 and 3 threads", a.index, a.epoch);
    }
    // 24 instructions / 4 = 6 batches per epoch: the sequence went into epoch 1.
    assert_eq!((one[7].epoch, one[7].index), (1, 1));
    // Another seed gives other batches.
    let mut other = Loader::new(data.clone(), loader_cfg(2, 4, 78)).unwrap();
    assert_ne!(other.next_batch().unwrap().pixels, one[0].pixels);
}

#[test]
fn loader_resumes_from_a_saved_position() {
    let data = small_synthetic(24);
    let mut l = Loader::new(data.clone(), loader_cfg(3, 4, 5)).unwrap();
    for _ in 0..5 {
        l.next_batch().unwrap();
    }
    let pos = l.position();
    assert_eq!(pos, LoaderPosition { seed: 5, epoch: 0, batch: 5 });
    let saved = pos.to_json();
    let expected: Vec<_> = (0..4).map(|_| l.next_batch().unwrap()).collect();
    drop(l);
    let restored = LoaderPosition::from_json(&saved).unwrap();
    // The position's seed wins over the config's.
    let mut r = Loader::resume(data.clone(), loader_cfg(1, 4, 999), restored).unwrap();
    for e in &expected {
        let got = r.next_batch().unwrap();
        assert!(got == *e, "resumed batch {} of epoch {} differs", e.index, e.epoch);
    }
    assert_eq!(r.position(), LoaderPosition { seed: 5, epoch: 1, batch: 3 });
    // A position past the end of an epoch is refused.
    let bad = LoaderPosition { seed: 5, epoch: 0, batch: 6 };
    let e = err_text(Loader::resume(data, loader_cfg(1, 4, 5), bad).map(|_| ()));
    assert!(e.contains("past the 6 batches"), "{e}");
    assert!(LoaderPosition::from_json("{\"seed\": 1}").is_err());
}

#[test]
fn loader_drop_stops_its_threads_while_they_wait() {
    let data = small_synthetic(12);
    for threads in [1, 4] {
        let l = Loader::new(data.clone(), loader_cfg(threads, 3, 0)).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        drop(l); // would hang here if a thread never saw the stop
    }
    let mut l = Loader::new(data, loader_cfg(2, 3, 0)).unwrap();
    l.next_batch().unwrap();
}

// ---------------------------------------------------------------------------------------------
// Bad data on disk

fn write_set(dir: &Path, videos: usize, frames: usize) -> (SyntheticSet, PathBuf) {
    let set = SyntheticSet::generate(&SynthConfig { videos, frames, size: 32, seed: 8 }).unwrap();
    let csv = set.write_epic(dir, |_, _| {}).unwrap();
    (set, csv)
}

#[test]
fn bad_frames_are_replaced_and_dead_clips_dropped() {
    let tmp = TempDir::new("bad-frames");
    let root = tmp.path();
    let (set, csv) = write_set(root, 8, 6);
    let id = |i: usize| set.videos[i].video_id.clone();
    // Video 0: frame 3 missing, frame 5 corrupt. Video 1: no frames at all. Video 2: all corrupt.
    std::fs::remove_file(frame_path(root, &id(0), 3)).unwrap();
    std::fs::write(frame_path(root, &id(0), 5), b"not a jpeg at all").unwrap();
    for f in 1..=6 {
        std::fs::remove_file(frame_path(root, &id(1), f)).unwrap();
        let bytes = std::fs::read(frame_path(root, &id(2), f)).unwrap();
        // Cut off the end: the header parses, the scan is incomplete.
        std::fs::write(frame_path(root, &id(2), f), &bytes[..bytes.len() * 9 / 10]).unwrap();
    }

    // The check decodes every frame, counts, and removes the two dead clips.
    let mut data = Dataset::open_epic(root, &csv).unwrap();
    let report = data.check(true, |_, _| {}).unwrap();
    assert_eq!(report.frames_missing, 1 + 6);
    assert_eq!(report.frames_unreadable, 1 + 6);
    assert_eq!(report.frames_found, 8 * 6 - 14);
    assert_eq!(report.clips_dropped, 2);
    assert_eq!(report.instructions_dropped, 2);
    assert_eq!((report.clips, report.instructions), (6, 6));
    assert_eq!((report.length_min, report.length_max, report.length_median), (6, 6, 6));
    let texts: HashSet<&str> = data.instructions().iter().map(|i| i.text.as_str()).collect();
    assert!(!texts.contains(set.videos[1].instruction.as_str()));

    // Without the check, loading meets them: the nearest readable frame stands in (earlier first).
    let data = Arc::new(Dataset::open_epic(root, &csv).unwrap());
    let clip_of = |i: usize| data.clips().iter().position(|c| c.video_id == id(i)).unwrap();
    let (got, _) = data.read_frame(clip_of(0), 3).unwrap();
    assert_eq!(got, 2);
    let (got, _) = data.read_frame(clip_of(0), 5).unwrap();
    assert_eq!(got, 4);
    assert_eq!(data.read_frame(clip_of(0), 6).unwrap().0, 6);
    assert_eq!(data.stats().frames_replaced, 2);
    assert!(data.read_frame(clip_of(1), 2).is_none());
    assert!(data.read_frame(clip_of(1), 4).is_none());
    assert_eq!(data.stats().clips_dropped, 1, "a dead clip is counted once");

    // The loader goes on: dead instructions are replaced by ones outside the batch.
    let mut loader = Loader::new(data.clone(), loader_cfg(2, 3, 3)).unwrap();
    let dead: HashSet<usize> = [1usize, 2].iter().map(|&i| data.clips()[clip_of(i)].instruction).collect();
    for _ in 0..6 {
        let b = loader.next_batch().unwrap();
        let distinct: HashSet<_> = b.instructions.iter().collect();
        assert_eq!(distinct.len(), 3);
        assert!(b.instructions.iter().all(|i| !dead.contains(i)), "{:?} uses a dead instruction", b.texts);
    }
    assert_eq!(data.stats().clips_dropped, 2);

    // The cheap check (header and end marker, no decoding) finds the same.
    let mut data = Dataset::open_epic(root, &csv).unwrap();
    let r = data.check(false, |_, _| {}).unwrap();
    assert_eq!((r.frames_missing, r.frames_unreadable, r.clips_dropped), (7, 7, 2));
}

#[test]
fn clip_whose_video_folder_is_missing_is_dropped_when_opening() {
    let tmp = TempDir::new("missing-video");
    let (set, csv) = write_set(tmp.path(), 4, 3);
    std::fs::remove_dir_all(tmp.path().join(&set.videos[3].video_id)).unwrap();
    let data = Dataset::open_epic(tmp.path(), &csv).unwrap();
    assert_eq!(data.dropped_at_open(), 1);
    assert_eq!(data.clips().len(), 3);
}

#[test]
fn errors_before_any_gpu_work_say_what_was_found() {
    let tmp = TempDir::new("errors");
    let root = tmp.path();
    let e = err_text(Dataset::open_epic(&root.join("nope"), &root.join("a.csv")));
    assert!(e.contains("data root") && e.contains("nope") && e.contains("does not exist"), "{e}");
    let e = err_text(Dataset::open_epic(root, &root.join("a.csv")));
    assert!(e.contains("annotation file") && e.contains("a.csv"), "{e}");
    // Header only.
    std::fs::write(root.join("empty.csv"), format!("{HEADER}\n")).unwrap();
    let e = err_text(Dataset::open_epic(root, &root.join("empty.csv")));
    assert!(e.contains("no annotated clips"), "{e}");
    // Rows, but no video folders.
    std::fs::write(
        root.join("rows.csv"),
        "a_0,P,vid_a,t,t,t,1,5,open door,o,1,d,2,x,y\nb_0,P,vid_b,t,t,t,1,5,shut door,o,1,d,2,x,y\n",
    )
    .unwrap();
    let e = err_text(Dataset::open_epic(root, &root.join("rows.csv")));
    assert!(e.contains("2 rows over 2 videos") && e.contains(&root.display().to_string()), "{e}");
    // Fewer instructions than the batch.
    let (_, csv) = write_set(&root.join("set"), 6, 3);
    let data = Arc::new(Dataset::open_epic(&root.join("set"), &csv).unwrap());
    let e = err_text(Loader::new(data.clone(), loader_cfg(1, 7, 0)).map(|_| ()));
    assert!(e.contains("a batch of 7 needs 7 distinct instructions, found 6 (in 6 clips)"), "{e}");
    assert!(Loader::new(data, loader_cfg(1, 6, 0)).is_ok());
    // Every clip unreadable: the check says so.
    for entry in std::fs::read_dir(root.join("set")).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            for f in std::fs::read_dir(&p).unwrap() {
                std::fs::write(f.unwrap().path(), b"x").unwrap();
            }
        }
    }
    let mut data = Dataset::open_epic(&root.join("set"), &csv).unwrap();
    let e = err_text(data.check(false, |_, _| {}));
    assert!(e.contains("no clip has a readable frame") && e.contains("18 unreadable"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// Synthetic videos

fn differing_pixels(a: &RgbImage, b: &RgbImage, tol: u8) -> Vec<(u32, u32)> {
    let mut v = Vec::new();
    for (x, y, p) in a.enumerate_pixels() {
        let q = b.get_pixel(x, y);
        if p.0.iter().zip(q.0.iter()).any(|(u, w)| u.abs_diff(*w) > tol) {
            v.push((x, y));
        }
    }
    v
}

fn inside_any(boxes: &[PixelBox], (x, y): (u32, u32)) -> bool {
    boxes.iter().any(|b| b.contains(x, y))
}

#[test]
fn mirrored_pairs_differ_only_in_the_direction_of_change() {
    // 60 videos: every one of the 30 pairs of the grammar once.
    let set = SyntheticSet::generate(&SynthConfig { videos: 60, frames: 12, size: 48, seed: 21 }).unwrap();
    assert_eq!(set.instruction_count(), 60);
    let mut families = HashSet::new();
    for pair in set.videos.chunks(2) {
        let (a, b) = (&pair[0], &pair[1]);
        assert_eq!(b.task, a.task.mirror());
        assert_ne!(a.instruction, b.instruction);
        families.insert(format!("{:?}", a.task.family));
        let boxes: Vec<PixelBox> = a.distractors.iter().chain(&b.distractors).copied().collect();
        let last = a.frames.len() - 1;
        // The frame of b that shows a's first state: its first (same start) or its last (reversal).
        let alike: Vec<(usize, usize)> =
            if a.task.mirror_is_reversal() { vec![(0, last), (last, 0)] } else { vec![(0, 0)] };
        for (fa, fb) in alike {
            let diff = differing_pixels(&a.frames[fa], &b.frames[fb], 0);
            let outside: Vec<_> = diff.iter().filter(|p| !inside_any(&boxes, **p)).collect();
            assert!(
                outside.is_empty(),
                "{} frame {fa} / {} frame {fb}: differ outside the distractors at {:?}",
                a.instruction,
                b.instruction,
                &outside[..outside.len().min(5)]
            );
        }
        // The goals differ in the target (outside the distractors).
        let goal = differing_pixels(&a.frames[last], &b.frames[last], 8);
        let outside = goal.iter().filter(|p| !inside_any(&boxes, **p)).count();
        assert!(
            outside >= 20,
            "{} / {}: goals differ in only {outside} pixels",
            a.instruction,
            b.instruction
        );
        // And each video changes over time.
        let change = differing_pixels(&a.frames[0], &a.frames[last], 8).len();
        assert!(change >= 20, "{}: first and last frames differ in {change} pixels", a.instruction);
    }
    assert_eq!(families.len(), 5);
    // Lamp videos: on ends brighter than it starts.
    let lamp = set.videos.iter().find(|v| v.task.family == Family::Lamp && v.task.first).unwrap();
    let mean =
        |img: &RgbImage| img.as_raw().iter().map(|&v| v as f64).sum::<f64>() / img.as_raw().len() as f64;
    assert!(mean(lamp.frames.last().unwrap()) > mean(&lamp.frames[0]) + 5.0);
}

#[test]
fn synthetic_set_is_seeded_and_sized() {
    let cfg = SynthConfig { videos: 7, frames: 9, size: 40, seed: 2 };
    let a = SyntheticSet::generate(&cfg).unwrap();
    let b = SyntheticSet::generate(&cfg).unwrap();
    assert_eq!(a.videos.len(), 7);
    for (x, y) in a.videos.iter().zip(&b.videos) {
        assert_eq!(x.instruction, y.instruction);
        assert_eq!(x.frames.len(), 9);
        assert_eq!(x.frames[4].dimensions(), (40, 40));
        assert_eq!(x.frames[4].as_raw(), y.frames[4].as_raw());
    }
    let c = SyntheticSet::generate(&SynthConfig { seed: 3, ..cfg.clone() }).unwrap();
    assert_ne!(a.videos[0].frames[0].as_raw(), c.videos[0].frames[0].as_raw());
    for bad in [
        SynthConfig { videos: 0, ..cfg.clone() },
        SynthConfig { frames: 1, ..cfg.clone() },
        SynthConfig { size: 8, ..cfg },
    ] {
        assert!(SyntheticSet::generate(&bad).is_err());
    }
}

#[test]
fn synthetic_set_on_disk_matches_memory() {
    let tmp = TempDir::new("synth-disk");
    let (set, csv) = write_set(tmp.path(), 5, 4);
    let rows = read_annotations(&csv).unwrap();
    assert_eq!(rows, set.annotations());
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with(HEADER));
    assert!(
        text.contains("\"['box:")
            || text.contains("\"['lamp:")
            || text.contains("['ball:")
            || text.contains("['block:")
    );
    let disk = Dataset::open_epic(tmp.path(), &csv).unwrap();
    let mem = set.clone().into_dataset().unwrap();
    assert_eq!(disk.clips(), mem.clips());
    assert_eq!(disk.instructions(), mem.instructions());
    // JPEG frames decode to the rendered size and stay close to the rendered pixels.
    let v = &set.videos[2];
    let img = disk.source().load(&v.video_id, 3).unwrap();
    assert_eq!(img.dimensions(), (32, 32));
    let err: f64 =
        img.as_raw().iter().zip(v.frames[2].as_raw()).map(|(a, b)| a.abs_diff(*b) as f64).sum::<f64>()
            / img.as_raw().len() as f64;
    assert!(err < 6.0, "mean JPEG error {err}");
}

// ---------------------------------------------------------------------------------------------
// Command line

fn cli(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_decisionnce")).args(args).output().unwrap()
}

#[test]
fn cli_synth_then_data_dump() {
    let tmp = TempDir::new("cli");
    let out = tmp.path().join("syn");
    let dump = tmp.path().join("dump");
    let o = cli(&[
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--videos",
        "6",
        "--frames",
        "8",
        "--size",
        "32",
        "--seed",
        "1",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("wrote 6 videos (48 frames of 32 x 32 px, 6 distinct instructions)"), "{stdout}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("writing videos: 6/6"));
    let csv = out.join("annotations.csv");
    let o = cli(&[
        "data",
        "--data-root",
        out.to_str().unwrap(),
        "--annotations",
        csv.to_str().unwrap(),
        "--dump",
        dump.to_str().unwrap(),
        "--samples",
        "3",
        "--frames",
        "3",
        "--resolution",
        "24",
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("frames: 48 found, 0 missing, 0 unreadable"), "{stdout}");
    assert!(stdout.contains("distinct instructions: 6"), "{stdout}");
    assert!(stdout.contains("clip length (frames): min 8, median 8, mean 8.0, max 8"), "{stdout}");
    let mut names: Vec<String> = std::fs::read_dir(&dump)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), 3);
    let instructions: HashSet<String> =
        read_annotations(&csv).unwrap().iter().map(|r| r.narration.replace(' ', "_")).collect();
    for (i, n) in names.iter().enumerate() {
        assert!(n.starts_with(&format!("{i:03}_")) && n.ends_with(".png"), "{n}");
        assert!(instructions.contains(&n[4..n.len() - 4]), "{n} names no instruction");
        let img = image::open(dump.join(n)).unwrap();
        assert_eq!((img.width(), img.height()), (3 * 24 + 2 * 4, 24));
    }
}

#[test]
fn cli_bad_path_exits_1() {
    let o =
        cli(&["data", "--data-root", "/nonexistent/decisionnce-root", "--annotations", "/nonexistent/a.csv"]);
    assert_eq!(o.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("/nonexistent/decisionnce-root") && stderr.contains("does not exist"),
        "{stderr}"
    );
}

/// A frame source whose every frame fails: the same trait serves sources that are not files.
struct Broken;
impl FrameSource for Broken {
    fn describe(&self) -> String {
        "broken".into()
    }
    fn has_video(&self, _: &str) -> bool {
        true
    }
    fn load(&self, _: &str, _: u32) -> Result<Arc<RgbImage>, decisionnce::data::FrameError> {
        Err(decisionnce::data::FrameError::Unreadable("always".into()))
    }
}

#[test]
fn loader_reports_an_instruction_that_nothing_can_replace() {
    let rows: Vec<Annotation> = (0..2)
        .map(|i| Annotation {
            video_id: format!("v{i}"),
            start_frame: 1,
            stop_frame: 3,
            narration: format!("task {i}"),
            ..Default::default()
        })
        .collect();
    let data = Arc::new(Dataset::from_annotations("broken", &rows, Arc::new(Broken)).unwrap());
    let mut l = Loader::new(data, loader_cfg(2, 2, 0)).unwrap();
    let e = err_text(l.next_batch());
    assert!(e.contains("has a readable frame"), "{e}");
    // The loader goes on after an error.
    assert!(l.next_batch().is_err());
}

#[test]
fn truncated_png_frames_are_unreadable_like_jpeg_ones() {
    use decisionnce::data::frames::{decode_bytes, decode_file};
    let tmp = TempDir::new("truncated-png");
    let img = RgbImage::from_fn(24, 20, |x, y| image::Rgb([(x * 9) as u8, (y * 11) as u8, (x + y) as u8]));
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png).unwrap();
    let png = png.into_inner();
    assert_eq!(decode_bytes(&png).unwrap(), img);
    // Cut inside the image data, and just before the IEND chunk (all pixels there, no end).
    for cut in [png.len() / 2, png.len() - 12] {
        assert!(decode_bytes(&png[..cut]).is_err(), "PNG cut at {cut} of {}", png.len());
        let path = tmp.path().join(format!("cut-{cut}.png"));
        std::fs::write(&path, &png[..cut]).unwrap();
        let e = format!("{:?}", decode_file(&path).unwrap_err());
        assert!(e.contains("truncated PNG") && e.contains(&format!("cut-{cut}.png")), "{e}");
    }
    // The frame check, with and without decoding.
    use decisionnce::data::{EpicFrames, FrameStatus};
    let frames = EpicFrames::new(tmp.path());
    std::fs::create_dir_all(tmp.path().join("v")).unwrap();
    std::fs::write(frame_path(tmp.path(), "v", 1), &png).unwrap();
    std::fs::write(frame_path(tmp.path(), "v", 2), &png[..png.len() - 12]).unwrap();
    for decode in [false, true] {
        assert_eq!(frames.probe("v", 1, decode), FrameStatus::Found, "decode {decode}");
        assert_eq!(frames.probe("v", 2, decode), FrameStatus::Unreadable, "decode {decode}");
    }
}

#[test]
fn invalid_utf8_and_tab_separated_annotations_are_named() {
    let tmp = TempDir::new("csv-encoding");
    let row =
        "P01_01_0,P01,P01_01,00:00:01.00,00:00:01.00,00:00:02.00,1,10,open door,open,0,door,1,['door'],[1]";
    // Invalid UTF-8 (a Latin-1 'é') on line 3.
    let mut bytes = format!("{HEADER}\n{row}\n").into_bytes();
    bytes.extend_from_slice(
        b"P01_01_1,P01,P01_01,00:00:01.00,00:00:01.00,00:00:02.00,1,10,caf\xe9,open,0,door,1,['door'],[1]\n",
    );
    let path = tmp.path().join("latin1.csv");
    std::fs::write(&path, &bytes).unwrap();
    let e = read_annotations(&path).unwrap_err().to_string();
    assert!(e.contains("latin1.csv line 3") && e.contains("UTF-8") && e.contains("0xe9"), "{e}");
    // The same rows separated by tabs.
    let tsv = format!("{}\n{}\n", HEADER.replace(',', "\t"), row.replace(',', "\t"));
    let path = tmp.path().join("rows.tsv");
    std::fs::write(&path, &tsv).unwrap();
    let e = read_annotations(&path).unwrap_err().to_string();
    assert!(e.contains("rows.tsv line 1") && e.contains("looks tab-separated"), "{e}");
    assert!(!e.contains("quote inside"), "{e}");
    // A comma-separated file with tabs inside a field is still CSV.
    let text = format!("{HEADER}\n{}\n", row.replace("open door", "open\tdoor"));
    assert_eq!(parse_annotations(&text, "x.csv").unwrap()[0].narration, "open\tdoor");
}
