//! CLIP checkpoints, configuration, tokenizer and preprocessing against the reference data that
//! scripts/make_clip_io_fixtures.py wrote with PyTorch and open_clip (tests/fixtures/clip_io/).
//! Host only: no adapter needed.

use decisionnce::clip::{ClipConfig, HostTensor, Shapes, StateDict, Tokenizer, preprocess_file};
use decisionnce::io::DType;
use serde_json::Value;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::OnceLock;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clip_io").join(name)
}

fn json(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture(name)).unwrap()).unwrap()
}

fn tokenizer() -> &'static Tokenizer {
    static T: OnceLock<Tokenizer> = OnceLock::new();
    T.get_or_init(|| Tokenizer::new().unwrap())
}

fn err_text<T: std::fmt::Debug>(r: decisionnce::Result<T>) -> String {
    r.expect_err("an error").to_string()
}

/// Each tensor's shape, sum and first values as PyTorch saw them.
fn check_against_expected(sd: &StateDict) {
    let want = json("tiny_clip_expected.json");
    let tensors = want["tensors"].as_object().unwrap();
    let mut names: Vec<&str> = sd.names().collect();
    let mut want_names: Vec<&str> = tensors.keys().map(String::as_str).collect();
    names.sort();
    want_names.sort();
    assert_eq!(names, want_names, "{}: tensor names", sd.source());
    for (name, w) in tensors {
        let t = sd.get(name).unwrap();
        let shape: Vec<usize> =
            w["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(t.shape, shape, "{name}: shape");
        let sum: f64 = t.data.iter().map(|&v| v as f64).sum();
        let abs: f64 = t.data.iter().map(|&v| (v as f64).abs()).sum();
        let want_sum = w["sum"].as_f64().unwrap();
        assert!((sum - want_sum).abs() <= 1e-9 * (1.0 + abs), "{name}: sum {sum} vs {want_sum}");
        for (i, v) in w["first"].as_array().unwrap().iter().enumerate() {
            assert_eq!(t.data[i] as f64, v.as_f64().unwrap(), "{name}[{i}]");
        }
    }
}

#[test]
fn pth_and_safetensors_load_identically() {
    let st = StateDict::load(fixture("tiny_clip.safetensors")).unwrap();
    let pth = StateDict::load(fixture("tiny_clip.pth")).unwrap();
    let nested = StateDict::load(fixture("tiny_clip_nested.pth")).unwrap();
    for sd in [&st, &pth, &nested] {
        check_against_expected(sd);
    }
    for (name, t) in st.iter() {
        for other in [&pth, &nested] {
            let o = other.get(name).unwrap();
            assert_eq!((&o.shape, &o.data), (&t.shape, &t.data), "{name} in {}", other.source());
        }
    }
    // Stored types survive as metadata: f16 and int64 in the .pth, f16 throughout the nested one.
    assert_eq!(st.get("positional_embedding").unwrap().dtype, DType::F32);
    assert_eq!(pth.get("positional_embedding").unwrap().dtype, DType::F16);
    assert_eq!(pth.get("visual.attnpool.c_proj.weight").unwrap().dtype, DType::F32);
    assert_eq!(pth.get("visual.bn1.num_batches_tracked").unwrap().dtype, DType::I64);
    assert_eq!(nested.get("token_embedding.weight").unwrap().dtype, DType::F16);
    // The strided and offset views were made contiguous: c_proj is [32, 64] stored transposed.
    let c = pth.get("visual.attnpool.c_proj.weight").unwrap();
    assert_eq!(c.shape, vec![32, 64]);
    let bias = pth.get("ln_final.bias").unwrap();
    assert_eq!(bias.data, st.get("ln_final.bias").unwrap().data);
}

#[test]
fn prefixes_and_nesting() {
    // {'state_dict': {'module.' + k: v}, 'step': 100}
    let w = StateDict::load(fixture("wrapped_state_dict.pth")).unwrap();
    let names: Vec<&str> = w.names().collect();
    assert_eq!(names, ["ln_final.bias", "ln_final.weight", "logit_scale", "text_projection"]);
    let st = StateDict::load(fixture("tiny_clip.safetensors")).unwrap();
    for name in names {
        assert_eq!(w.get(name).unwrap(), st.get(name).unwrap(), "{name}");
    }
    // safetensors keys lose the wrapper prefixes too, in any combination.
    let mut sd = StateDict::new("memory");
    sd.insert("module.model.visual.conv1.weight", HostTensor::new(&[2], vec![1.0, 2.0]).unwrap());
    sd.insert("model.logit_scale", HostTensor::new(&[], vec![4.5]).unwrap());
    let back = StateDict::from_bytes(&sd.to_safetensors_bytes().unwrap(), "prefixed.safetensors").unwrap();
    let names: Vec<&str> = back.names().collect();
    assert_eq!(names, ["logit_scale", "visual.conv1.weight"]);
    // Two keys that become the same name are an error naming both.
    sd.insert("logit_scale", HostTensor::new(&[], vec![1.0]).unwrap());
    let e = err_text(StateDict::from_bytes(&sd.to_safetensors_bytes().unwrap(), "clash.safetensors"));
    assert!(e.contains("clash.safetensors") && e.contains("logit_scale"), "{e}");
}

#[test]
fn saves_safetensors_with_clip_names() {
    let pth = StateDict::load(fixture("tiny_clip_nested.pth")).unwrap();
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-clip-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("resaved.safetensors");
    pth.save_safetensors(&path).unwrap();
    let back = StateDict::load(&path).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    check_against_expected(&back);
    assert_eq!(back.get("visual.bn1.num_batches_tracked").unwrap().dtype, DType::I64);
    assert_eq!(back.get("token_embedding.weight").unwrap().dtype, DType::F32);
}

#[test]
fn config_inferred_from_shapes() {
    let sd = StateDict::load(fixture("tiny_clip.pth")).unwrap();
    let cfg = ClipConfig::from_state_dict(&sd).unwrap();
    let want = &json("tiny_clip_expected.json")["config"];
    let n = |k: &str| want[k].as_u64().unwrap() as usize;
    assert_eq!(cfg.embed_dim, n("embed_dim"));
    let layers: Vec<usize> =
        want["vision_layers"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    assert_eq!(cfg.vision.layers.to_vec(), layers);
    assert_eq!(cfg.vision.width, n("vision_width"));
    assert_eq!(cfg.vision.heads, n("vision_heads"));
    assert_eq!(cfg.vision.image_resolution, n("image_resolution"));
    assert_eq!(cfg.vision.output_dim, n("embed_dim"));
    assert_eq!(cfg.text.context_length, n("context_length"));
    assert_eq!(cfg.text.vocab_size, n("vocab_size"));
    assert_eq!(cfg.text.width, n("transformer_width"));
    assert_eq!(cfg.text.heads, n("transformer_heads"));
    assert_eq!(cfg.text.layers, n("transformer_layers"));
    assert_eq!(cfg.name(), "custom");
    // The configuration names exactly the tensors open_clip's model has, with their shapes.
    cfg.check(&sd).unwrap();
    let specs = cfg.tensors();
    assert_eq!(specs.len(), sd.len());
    for s in &specs {
        assert_eq!(sd.shape(&s.name), Some(s.shape.as_slice()), "{}", s.name);
    }
    // RN50 and RN101 read back from their own shapes.
    for want in [ClipConfig::rn50(), ClipConfig::rn101()] {
        let shapes = Shapes::from_specs(want.name(), &want.tensors());
        assert_eq!(ClipConfig::from_state_dict(&shapes).unwrap(), want);
    }
    assert_eq!(ClipConfig::rn50().tensors().iter().filter(|s| s.name.starts_with("visual.")).count(), 339);
}

#[test]
fn missing_and_misshaped_tensors_are_named() {
    let mut sd = StateDict::load(fixture("tiny_clip.safetensors")).unwrap();
    let e = err_text(sd.take("visual.conv9.weight", &[1]));
    assert!(e.contains("missing tensor 'visual.conv9.weight'") && e.contains("tiny_clip.safetensors"), "{e}");
    let e = err_text(sd.take("text_projection", &[64, 31]));
    assert!(e.contains("'text_projection' has shape [64, 32], expected [64, 31]"), "{e}");
    let t = sd.take("text_projection", &[64, 32]).unwrap();
    assert_eq!(t.numel(), 64 * 32);
    let e = err_text(ClipConfig::from_state_dict(&sd));
    assert!(e.contains("missing tensor 'text_projection'"), "{e}");
    sd.insert("text_projection", t);

    let cfg = ClipConfig::from_state_dict(&sd).unwrap();
    sd.remove("transformer.resblocks.1.mlp.c_fc.bias");
    sd.insert("visual.layer3.2.bn1.running_var", HostTensor::new(&[3], vec![1.0; 3]).unwrap());
    let e = err_text(cfg.check(&sd));
    assert!(e.contains("'transformer.resblocks.1.mlp.c_fc.bias'"), "{e}");
    assert!(e.contains("'visual.layer3.2.bn1.running_var' is [3], expected [8]"), "{e}");

    let mut sd = StateDict::load(fixture("tiny_clip.safetensors")).unwrap();
    sd.remove("visual.layer1.0.conv1.weight");
    let e = err_text(ClipConfig::from_state_dict(&sd));
    assert!(e.contains("'visual.layer1.0.conv1.weight'"), "{e}");
    let mut sd = StateDict::load(fixture("tiny_clip.safetensors")).unwrap();
    sd.insert("visual.attnpool.positional_embedding", HostTensor::new(&[6, 64], vec![0.0; 6 * 64]).unwrap());
    let e = err_text(ClipConfig::from_state_dict(&sd));
    assert!(e.contains("square grid"), "{e}");
    let e = err_text(sd.ensure_consumed(&["num_batches_tracked"]));
    assert!(e.contains("unexpected tensors"), "{e}");
}

/// A stored zip like torch.save writes, from (name, bytes) entries.
fn zip_of(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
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

#[test]
fn corrupt_and_truncated_files_are_errors() {
    let bytes = std::fs::read(fixture("tiny_clip.pth")).unwrap();
    // Truncated anywhere: the zip directory is gone.
    for cut in [0, 3, 10, 100, 4096, bytes.len() / 2, bytes.len() - 30, bytes.len() - 1] {
        let e = err_text(StateDict::from_bytes(&bytes[..cut], "cut.pth"));
        assert!(e.contains("cut.pth"), "{e}");
    }
    // Flipped bytes inside an entry fail its checksum, or the pickle, never a panic.
    for at in (200..bytes.len()).step_by(bytes.len() / 37) {
        let mut b = bytes.clone();
        b[at] ^= 0x5a;
        let _ = StateDict::from_bytes(&b, "flipped.pth");
    }
    // A well-formed archive holding a truncated pickle names the opcode where it stopped.
    let entries = entries_of(&bytes);
    let pkl = entries.iter().position(|(n, _)| n.ends_with("data.pkl")).unwrap();
    let full = entries[pkl].1.clone();
    for cut in [1, 2, 40, full.len() / 3, full.len() - 1] {
        let mut e2 = entries.clone();
        e2[pkl].1.truncate(cut);
        let e = err_text(StateDict::from_bytes(&zip_of(&e2), "short.pth"));
        assert!(e.contains("short.pth") && e.contains("data.pkl"), "{e}");
        assert!(e.contains("truncated") || e.contains("STOP") || e.contains("stack"), "{e}");
    }
    // An unknown opcode is named.
    let mut e2 = entries.clone();
    e2[pkl].1 = b"\x80\x02P0\n.".to_vec();
    let e = err_text(StateDict::from_bytes(&zip_of(&e2), "persid.pth"));
    assert!(e.contains("PERSID"), "{e}");
    // A storage cut short is named with its tensor.
    let mut e2 = entries.clone();
    let big = e2.iter().position(|(n, d)| n.contains("/data/") && d.len() > 1000).unwrap();
    e2[big].1.truncate(100);
    let e = err_text(StateDict::from_bytes(&zip_of(&e2), "storage.pth"));
    assert!(e.contains("tensor '") && e.contains("truncated"), "{e}");
    // Not a state dict at all.
    let e = err_text(StateDict::load(fixture("module_object.pth")));
    assert!(e.contains("torch.nn.modules.linear.Linear") && e.contains("state_dict"), "{e}");
    let e = err_text(StateDict::load(fixture("torchscript.pt")));
    assert!(e.contains("TorchScript"), "{e}");
    let e = err_text(StateDict::load(fixture("legacy.pth")));
    assert!(e.contains("legacy"), "{e}");
    let e = err_text(StateDict::from_bytes(b"hello world, not a checkpoint", "text.bin"));
    assert!(e.contains("neither"), "{e}");
    let e = err_text(StateDict::from_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":", "bad.safetensors"));
    assert!(e.contains("bad.safetensors"), "{e}");
    let e = err_text(StateDict::load(fixture("no_such_file.pth")));
    assert!(e.contains("no_such_file.pth"), "{e}");
}

#[test]
fn tokenizer_matches_open_clip() {
    let tok = tokenizer();
    let cases = json("tokens.json");
    let ids = |v: &Value| -> Vec<u32> {
        v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect()
    };
    let mut n = 0;
    for c in cases["cases"].as_array().unwrap() {
        let text = c["text"].as_str().unwrap();
        assert_eq!(tok.encode_text(text).unwrap(), ids(&c["bpe"]), "BPE of {text:?}");
        let want = ids(&c["ids"]);
        if c["too_long"].as_bool().unwrap() {
            let e = err_text(tok.encode(text, false));
            assert!(e.contains("context length 77"), "{e}");
            assert_eq!(tok.encode(text, true).unwrap(), want, "truncated {text:?}");
            assert_eq!(want[76], 49407);
        } else {
            assert_eq!(tok.encode(text, false).unwrap(), want, "{text:?}");
            assert_eq!(tok.encode(text, true).unwrap(), want, "{text:?}");
        }
        n += 1;
    }
    assert!(n >= 20);
    // Random mixtures of scripts, emoji, quotes, ligatures, entities and control characters.
    let random = json("tokens_random.json");
    for c in random.as_array().unwrap() {
        let text = c["text"].as_str().unwrap();
        assert_eq!(tok.encode_text(text).unwrap(), ids(&c["bpe"]), "BPE of {text:?}");
    }
    assert_eq!(random.as_array().unwrap().len(), 400);
    // Literal special tokens in the text, as CLIP's own tokenizer treats them.
    for c in cases["clip_specials"].as_array().unwrap() {
        let text = c["text"].as_str().unwrap();
        assert_eq!(tok.encode_text(text).unwrap(), ids(&c["bpe"]), "{text:?}");
    }
    let batch = tok.encode_batch(&["a photo", "a dog"], false).unwrap();
    assert_eq!(batch.len(), 2 * 77);
    assert_eq!(&batch[77..80], &[49406, 320, 1929]);
    assert_eq!(tok.decode(&tok.encode("Pick up the red cup!", false).unwrap()), "pick up the red cup !");
    let short = Tokenizer::new().unwrap().with_context_length(5);
    assert_eq!(short.encode("a b c", false).unwrap().len(), 5);
    assert!(short.encode("a b c d", false).is_err());
    assert_eq!(short.encode("a b c d", true).unwrap()[4], 49407);
}

#[test]
fn preprocessing_matches_open_clip() {
    // The resize reproduces Pillow's fixed-point arithmetic, so the 8-bit pixels are identical and
    // what could differ is the f32 rounding of (v / 255 - mean) / std in PyTorch (a division by a
    // reciprocal, say): a few ulps of values below 2.2. On this fixture the results are bit-equal.
    // 1e-5 allows the ulps and is far below one 8-bit level after normalisation (1/255/0.27 = 0.0146).
    let want = StateDict::load(fixture("pixels.safetensors")).unwrap();
    assert_eq!(want.len(), 9);
    for (key, t) in want.iter() {
        let (name, size) = key.rsplit_once('_').unwrap();
        let size: usize = size.parse().unwrap();
        assert_eq!(t.shape, vec![3, size, size]);
        let got = preprocess_file(fixture(&format!("image_{name}.png")), size).unwrap();
        let worst = got.iter().zip(&t.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "{key}: max difference {worst}");
    }
    let e = err_text(preprocess_file(fixture("tokens.json"), 16));
    assert!(e.contains("tokens.json"), "{e}");
}

#[test]
fn mutated_pickles_never_panic() {
    use decisionnce::io::pickle::unpickle;
    let bytes = std::fs::read(fixture("tiny_clip_nested.pth")).unwrap();
    let entries = entries_of(&bytes);
    let pkl = &entries.iter().find(|(n, _)| n.ends_with("data.pkl")).unwrap().1;
    assert!(unpickle(pkl, "nested").is_ok());
    for at in (0..pkl.len()).step_by(17) {
        for b in [0x00, 0x28, 0x4b, 0x85, 0xff] {
            let mut p = pkl.clone();
            p[at] = b;
            let _ = unpickle(&p, "mutated");
        }
    }
    // Through the whole loader, on a small archive: every byte of its pickle changed.
    let small = entries_of(&std::fs::read(fixture("wrapped_state_dict.pth")).unwrap());
    let at_pkl = small.iter().position(|(n, _)| n.ends_with("data.pkl")).unwrap();
    for at in 0..small[at_pkl].1.len() {
        for b in [0x00, 0x85, 0xff] {
            let mut e = small.clone();
            e[at_pkl].1[at] = b;
            let _ = StateDict::from_bytes(&zip_of(&e), "mutated.pth");
        }
    }
    // A million nested tuples: no recursion anywhere, a plain error.
    let mut deep = b"\x80\x02N".to_vec();
    deep.extend(std::iter::repeat_n(0x85u8, 1_000_000));
    deep.push(b'.');
    let e = err_text(StateDict::from_bytes(&zip_of(&[("archive/data.pkl".into(), deep)]), "deep.pth"));
    assert!(e.contains("holds a tuple"), "{e}");
}

#[test]
fn command_line() {
    let bin = env!("CARGO_BIN_EXE_decisionnce");
    let run = |args: &[&str]| std::process::Command::new(bin).args(args).output().unwrap();
    let cases = json("tokens.json");
    let case = |i: usize| &cases["cases"][i];
    let out = run(&["tokenize", case(0)["text"].as_str().unwrap(), case(15)["text"].as_str().unwrap()]);
    assert!(out.status.success());
    let lines: Vec<String> = String::from_utf8(out.stdout).unwrap().lines().map(str::to_owned).collect();
    for (line, i) in lines.iter().zip([0, 15]) {
        let want: Vec<String> = case(i)["ids"].as_array().unwrap().iter().map(|v| v.to_string()).collect();
        assert_eq!(line, &want.join(" "));
    }
    let long = case(30)["text"].as_str().unwrap();
    assert!(case(30)["too_long"].as_bool().unwrap());
    let out = run(&["tokenize", long]);
    assert_eq!(out.status.code(), Some(1));
    assert!(out.stdout.is_empty());
    assert!(String::from_utf8_lossy(&out.stderr).contains("context length 77"));
    let out = run(&["tokenize", "--truncate", long]);
    assert!(out.status.success());
    assert_eq!(String::from_utf8(out.stdout).unwrap().split_whitespace().count(), 77);

    let pth = fixture("tiny_clip_nested.pth");
    let out = run(&["checkpoint", "inspect", pth.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("layers [2, 1, 3, 1]") && text.contains("every CLIP tensor is present"), "{text}");
    assert!(text.contains("visual.attnpool.c_proj.weight"), "{text}");
    let out = run(&["checkpoint", "inspect", fixture("wrapped_state_dict.pth").to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a CLIP ModifiedResNet state dict"));
}

/// A scratch folder of this test's own, removed at the end.
fn scratch(test: &str) -> PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-clip-io-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A small noisy image encoded as `format`.
fn encoded(format: image::ImageFormat, w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 7 + y * 13) as u8, (x * y) as u8, (x ^ y) as u8])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    out.into_inner()
}

#[test]
fn truncated_images_are_errors_naming_the_file() {
    use image::ImageFormat::{Jpeg, Png};
    let dir = scratch("truncated");
    for (format, ext, wanted) in [(Jpeg, "jpg", "truncated JPEG"), (Png, "png", "truncated PNG")] {
        let bytes = encoded(format, 40, 30);
        let whole = dir.join(format!("whole.{ext}"));
        std::fs::write(&whole, &bytes).unwrap();
        assert_eq!(preprocess_file(&whole, 16).unwrap().len(), 3 * 16 * 16);
        // Padding after the end marker is allowed.
        let padded = dir.join(format!("padded.{ext}"));
        std::fs::write(&padded, [&bytes[..], b"\0\0\n"].concat()).unwrap();
        assert!(preprocess_file(&padded, 16).is_ok(), "{ext} with trailing padding");
        for cut in [bytes.len() / 2, bytes.len() - 1, bytes.len() - 12] {
            let path = dir.join(format!("cut-{cut}.{ext}"));
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let e = err_text(preprocess_file(&path, 16));
            assert!(e.contains(&path.display().to_string()) && e.contains(wanted), "{ext} cut at {cut}: {e}");
            // The data pipeline reads it the same way.
            assert!(decisionnce::data::frames::decode_file(&path).is_err(), "{ext} cut at {cut}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_image_too_large_to_decode_says_its_size_and_the_limit() {
    // A real JPEG whose frame header claims 60000 x 50000 pixels (9 GB decoded).
    let mut bytes = encoded(image::ImageFormat::Jpeg, 16, 16);
    let sof = bytes.windows(2).position(|w| w[0] == 0xFF && (w[1] == 0xC0 || w[1] == 0xC2)).unwrap();
    bytes[sof + 5..sof + 7].copy_from_slice(&50000u16.to_be_bytes());
    bytes[sof + 7..sof + 9].copy_from_slice(&60000u16.to_be_bytes());
    let dir = scratch("huge");
    let path = dir.join("huge.jpg");
    std::fs::write(&path, &bytes).unwrap();
    let e = err_text(preprocess_file(&path, 16));
    assert!(e.contains("huge.jpg") && e.contains("60000x50000 pixels") && e.contains("512 MiB"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
