//! Every WGSL program the engine can build parses and validates with naga: no adapter needed.

#[test]
fn every_shader_program_validates() {
    let programs = decisionnce::ops::all_shader_programs();
    assert!(programs.len() >= decisionnce::ops::SHADER_FILES.len());
    let mut failures = Vec::new();
    for p in &programs {
        if let Err(e) = decisionnce::gpu::parse_and_validate(&p.key, &p.code) {
            failures.push(e.to_string());
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} programs failed:\n{}",
        failures.len(),
        programs.len(),
        failures.join("\n")
    );
}

#[test]
fn every_shader_file_is_registered() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            let stem = path.file_stem().unwrap().to_str().unwrap().to_string();
            assert!(
                decisionnce::ops::SHADER_FILES.iter().any(|(n, _)| *n == stem)
                    || decisionnce::ops::SHADER_PARTS.contains(&stem.as_str()),
                "{} is listed in neither ops::SHADER_FILES nor ops::SHADER_PARTS",
                path.display()
            );
        }
    }
}
