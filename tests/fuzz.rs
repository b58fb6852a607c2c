//! A bounded fuzz campaign over the parsers that read user files: the safetensors reader, the
//! pickle machine and the `.pth` loader, the annotation CSV reader and the image decoder. Each
//! target gets random bytes and random mutations (bit flips, truncations, byte insertions and
//! deletions, overwrites with boundary values, splices with another valid file) of valid files,
//! and must return (a value or an error) without panicking. Host only: no adapter needed.
//!
//! `DECISIONNCE_FUZZ_CASES=N` runs N cases per target instead of the default (a longer campaign,
//! for whoever changes a parser); `DECISIONNCE_FUZZ_SEED=S` changes the seed. A failure names the
//! target, seed and case, and writes the input that panicked to the temp folder.

use decisionnce::clip::{ClipConfig, StateDict};
use decisionnce::data::annotations::{EPIC_COLUMNS, parse_annotation_bytes};
use decisionnce::io::TensorFile;
use decisionnce::io::image::decode_image;
use decisionnce::io::pickle::unpickle;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::io::{Read, Write};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;

/// Cases per target in `cargo test` (the whole file stays within a few seconds here).
const DEFAULT_CASES: usize = 4000;

fn cases() -> usize {
    std::env::var("DECISIONNCE_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(DEFAULT_CASES)
}

fn seed() -> u64 {
    std::env::var("DECISIONNCE_FUZZ_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(0x5eed)
}

fn fixture(path: &str) -> Vec<u8> {
    std::fs::read(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(path)).unwrap()
}

/// Bytes that often sit on a parser's boundaries.
const BOUNDARY: [u8; 10] = [0x00, 0x01, 0x7f, 0x80, 0xff, b'"', b',', b'\n', b'\t', b'('];

/// One random mutation of `input` (or fresh random bytes), `donors` giving material to splice in.
fn mutate(rng: &mut StdRng, input: &[u8], donors: &[Vec<u8>]) -> Vec<u8> {
    let mut b = input.to_vec();
    let rounds = 1 + rng.random_range(0..4);
    for _ in 0..rounds {
        let len = b.len();
        match rng.random_range(0..9) {
            // Fresh random bytes.
            0 => {
                b = (0..rng.random_range(0..256)).map(|_| rng.random()).collect();
            }
            // Flip a bit.
            1 if len > 0 => {
                let at = rng.random_range(0..len);
                b[at] ^= 1 << rng.random_range(0..8);
            }
            // Truncate.
            2 if len > 0 => b.truncate(rng.random_range(0..len)),
            // Insert random bytes.
            3 => {
                let at = rng.random_range(0..=len);
                let n = rng.random_range(1..16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                b.splice(at..at, bytes);
            }
            // Delete a range.
            4 if len > 0 => {
                let at = rng.random_range(0..len);
                let end = (at + rng.random_range(1..64)).min(len);
                b.drain(at..end);
            }
            // Overwrite with a boundary value (or a run of 0xff: huge lengths).
            5 if len > 0 => {
                let at = rng.random_range(0..len);
                let v = BOUNDARY[rng.random_range(0..BOUNDARY.len())];
                let n = rng.random_range(1..9).min(len - at);
                b[at..at + n].iter_mut().for_each(|x| *x = v);
            }
            // Splice: a prefix of this input and a suffix of a donor.
            6 if !donors.is_empty() => {
                let d = &donors[rng.random_range(0..donors.len())];
                let cut = rng.random_range(0..=len);
                let from = rng.random_range(0..=d.len());
                b.truncate(cut);
                b.extend_from_slice(&d[from..]);
            }
            // Duplicate a range (repeated structure: nested containers, repeated chunks).
            7 if len > 0 => {
                let at = rng.random_range(0..len);
                let end = (at + rng.random_range(1..64)).min(len);
                let piece = b[at..end].to_vec();
                let to = rng.random_range(0..=b.len());
                b.splice(to..to, piece);
            }
            // Change one byte to anything.
            _ if len > 0 => {
                let at = rng.random_range(0..len);
                b[at] = rng.random();
            }
            _ => b.push(rng.random()),
        }
    }
    b
}

/// Runs `target` on `cases` inputs (the valid ones first, unchanged, then mutations), failing
/// with the seed and case of the first panic.
fn campaign(name: &str, valid: &[Vec<u8>], target: &dyn Fn(&[u8])) {
    let (n, seed) = (cases(), seed());
    let mut rng =
        StdRng::seed_from_u64(seed ^ name.bytes().fold(0u64, |h, b| h.wrapping_mul(131) ^ b as u64));
    for case in 0..n + valid.len() {
        let input = if case < valid.len() {
            valid[case].clone()
        } else {
            let base = &valid[rng.random_range(0..valid.len())];
            mutate(&mut rng, base, valid)
        };
        if catch_unwind(AssertUnwindSafe(|| target(&input))).is_err() {
            let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
                .join(format!("decisionnce-fuzz-{name}-{seed}-{case}.bin"));
            let _ = std::fs::write(&path, &input);
            panic!(
                "{name}: case {case} (DECISIONNCE_FUZZ_SEED={seed}) panicked on {} bytes, saved to {}",
                input.len(),
                path.display()
            );
        }
    }
}

fn entries_of(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap();
    (0..z.len())
        .map(|i| {
            let mut f = z.by_index(i).unwrap();
            let mut v = Vec::new();
            f.read_to_end(&mut v).unwrap();
            (f.name().to_string(), v)
        })
        .collect()
}

fn zip_of(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

#[test]
fn safetensors_reader_never_panics() {
    let valid = vec![
        fixture("objective_t_f2.safetensors"),
        fixture("objective_t_f3_scale10.safetensors"),
        fixture("adam.safetensors"),
    ];
    campaign("safetensors", &valid, &|bytes| {
        if let Ok(file) = TensorFile::from_bytes("fuzz.safetensors", bytes.to_vec()) {
            for name in file.names() {
                let _ = file.shape(&name);
                let _ = file.f32(&name);
                let _ = file.f64(&name);
            }
            let _ = file.metadata("variant");
        }
        // The same bytes as a checkpoint.
        if let Ok(sd) = StateDict::from_bytes(bytes, "fuzz.safetensors") {
            for (_, t) in sd.iter() {
                let _ = t.shape.iter().product::<usize>();
            }
        }
    });
}

#[test]
fn checkpoint_header_and_configuration_never_panic() {
    // The header of a real CLIP checkpoint mutated, its data kept: the state dict and the
    // configuration read off its shapes (a parser of shapes) must not panic.
    let file = fixture("clip_io/tiny_clip.safetensors");
    let header_len = 8 + u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let (header, data) = file.split_at(header_len);
    assert!(ClipConfig::from_state_dict(&StateDict::from_bytes(&file, "tiny_clip").unwrap()).is_ok());
    campaign("checkpoint-header", &[header.to_vec()], &|h| {
        let mut bytes = h.to_vec();
        if h.len() >= 8 {
            // Mostly keep the length field consistent, so the JSON is what gets tested.
            let n = (h.len() - 8) as u64;
            if h[0] & 1 == 0 || h.len() < 16 {
                bytes[..8].copy_from_slice(&n.to_le_bytes());
            }
        }
        bytes.extend_from_slice(data);
        if let Ok(sd) = StateDict::from_bytes(&bytes, "fuzz.safetensors") {
            let _ = ClipConfig::from_state_dict(&sd);
        }
    });
}

#[test]
fn pickle_machine_never_panics() {
    let mut valid: Vec<Vec<u8>> =
        ["clip_io/wrapped_state_dict.pth", "clip_io/module_object.pth", "clip_io/tiny_clip_nested.pth"]
            .iter()
            .flat_map(|f| entries_of(&fixture(f)))
            .filter(|(n, _)| n.ends_with("data.pkl"))
            .map(|(_, d)| d)
            .collect();
    valid.push(b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01K\x01X\x01\x00\x00\x00bq\x02]q\x03(\x88NG@\x04\x00\x00\x00\x00\x00\x00eX\x01\x00\x00\x00cq\x04K\x01K\x02\x86q\x05u.".to_vec());
    campaign("pickle", &valid, &|bytes| {
        if let Ok(p) = unpickle(bytes, "fuzz.pkl") {
            let _ = p.type_name(p.root);
        }
    });
}

#[test]
fn pth_loader_never_panics() {
    // Whole archives (mostly stopped by the zip reader and its checksums), and archives rebuilt
    // around a mutated pickle or storage, which reach the state dict builder.
    let archives: Vec<Vec<u8>> =
        ["clip_io/wrapped_state_dict.pth", "clip_io/module_object.pth", "clip_io/legacy.pth"]
            .iter()
            .map(|f| fixture(f))
            .collect();
    campaign("pth", &archives, &|bytes| {
        let _ = StateDict::from_bytes(bytes, "fuzz.pth");
    });
    let entries = entries_of(&fixture("clip_io/wrapped_state_dict.pth"));
    let parts: Vec<Vec<u8>> = entries.iter().map(|(_, d)| d.clone()).collect();
    let names: Vec<String> = entries.iter().map(|(n, _)| n.clone()).collect();
    campaign("pth-entries", &parts, &|bytes| {
        // Put the mutated bytes in place of the entry they most resemble (the first of that length
        // or the pickle), so the rest of the archive stays valid.
        let at = parts
            .iter()
            .position(|p| p.len() == bytes.len())
            .unwrap_or_else(|| names.iter().position(|n| n.ends_with("data.pkl")).unwrap());
        let mut e = entries.clone();
        e[at].1 = bytes.to_vec();
        let _ = StateDict::from_bytes(&zip_of(&e), "fuzz.pth");
    });
}

#[test]
fn annotation_reader_never_panics() {
    let header = EPIC_COLUMNS.join(",");
    let rows = [
        "P01_01_0,P01,P01_01,00:00:01.00,00:00:01.00,00:00:02.00,1,10,open door,open,0,door,1,['door'],[1]",
        "P01_01_1,P01,P01_01,00:00:02.00,00:00:02.00,00:00:03.00,11,30,\"put \"\"mug\"\", then, cup\",put,1,mug,2,\"['mug', 'cup']\",\"[2, 3]\"",
        "P02_03_7,P02,P02_03,00:01:00.00,00:01:00.00,00:01:02.50,1500,1562,\"wash\nthe plate\",wash,2,plate,4,['plate'],[4]",
    ];
    let valid = vec![
        format!("{header}\n{}\n{}\n{}\n", rows[0], rows[1], rows[2]).into_bytes(),
        format!("\u{feff}{header}\r\n{}\r\n", rows[1]).into_bytes(),
        format!("{}\n{}\n", rows[0], rows[2]).into_bytes(),
        "video_id,start_frame,stop_frame,narration\nP01,1,5,take cup\n".as_bytes().to_vec(),
    ];
    campaign("annotations", &valid, &|bytes| {
        let _ = parse_annotation_bytes(bytes, "fuzz.csv");
    });
}

#[test]
fn image_decoder_never_panics() {
    let img =
        image::RgbImage::from_fn(24, 16, |x, y| image::Rgb([(x * 10) as u8, (y * 15) as u8, (x ^ y) as u8]));
    let gray = image::GrayAlphaImage::from_fn(9, 13, |x, y| image::LumaA([(x * y) as u8, 200]));
    let encode = |img: &image::DynamicImage, format| {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, format).unwrap();
        out.into_inner()
    };
    let valid = vec![
        encode(&img.clone().into(), image::ImageFormat::Jpeg),
        encode(&img.into(), image::ImageFormat::Png),
        encode(&gray.into(), image::ImageFormat::Png),
        fixture("clip_io/image_rgba.png"),
    ];
    campaign("image", &valid, &|bytes| {
        // What reads a decoded image next: CLIP's preprocessing, at an odd and a small size.
        if let Ok(img) = decode_image(bytes, "fuzz.img") {
            for size in [7, 16] {
                let _ = decisionnce::clip::preprocess(&img, size);
            }
        }
        let _ = decisionnce::data::frames::decode_bytes(bytes);
    });
}

/// The harness itself: a target that panics on some mutation is reported with its case, and the
/// input is saved.
#[test]
fn a_panicking_target_is_reported() {
    let target = |bytes: &[u8]| assert_eq!(bytes.len(), 10, "length changed");
    let report = catch_unwind(|| campaign("self-check", &[b"0123456789".to_vec()], &target)).unwrap_err();
    let message = report.downcast_ref::<String>().cloned().unwrap_or_default();
    assert!(message.starts_with("self-check: case ") && message.contains("saved to "), "{message}");
    let saved = PathBuf::from(message.rsplit("saved to ").next().unwrap());
    let input = std::fs::read(&saved).unwrap();
    assert_ne!(input.len(), 10, "the saved input is the one that panicked");
    std::fs::remove_file(saved).unwrap();
}
