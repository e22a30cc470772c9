//! The `mlbvh` example CLI: JSON output, equal digests across backends,
//! and one clear error line for every bad input.

mod common;

use std::process::Command;

fn cli() -> Command {
    // cargo test builds the examples next to the test binaries' folder.
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    let path = dir.join("examples").join(format!("mlbvh{}", std::env::consts::EXE_SUFFIX));
    assert!(path.exists(), "example binary not built at {}", path.display());
    Command::new(path)
}

fn json_of(out: &std::process::Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout
        .lines()
        .last()
        .unwrap_or_else(|| panic!("no stdout; stderr: {}", String::from_utf8_lossy(&out.stderr)));
    serde_json::from_str(last).unwrap()
}

#[test]
fn blocks_json_has_every_field_and_backends_agree() {
    let scene = common::data("good/dragon_vrip_res4.ply.gz");
    let run = |backend: &str| {
        cli()
            .args(["blocks", scene.to_str().unwrap(), "--gpu-budget", "4MiB", "--backend", backend, "--json"])
            .output()
            .unwrap()
    };
    let cpu = run("cpu");
    assert!(cpu.status.success(), "{}", String::from_utf8_lossy(&cpu.stderr));
    let c = json_of(&cpu);
    for key in [
        "triangles",
        "dropped",
        "blocks",
        "block_triangles",
        "max_block_bytes",
        "budget_bytes",
        "peak_gpu_bytes",
        "backend",
        "adapter",
        "seconds",
        "digest",
    ] {
        assert!(c.get(key).is_some(), "missing {key}");
    }
    for key in ["load", "bounds", "morton", "sort", "blocking"] {
        assert!(c["seconds"][key].is_number(), "missing seconds.{key}");
    }
    assert_eq!(c["triangles"], 11_102);
    assert_eq!(c["backend"], "cpu");
    if common::gpu().is_none() {
        return;
    }
    let g = json_of(&run("gpu"));
    assert_eq!(g["backend"], "gpu");
    assert_eq!(g["digest"], c["digest"]);
    assert!(g["peak_gpu_bytes"].as_u64().unwrap() <= g["budget_bytes"].as_u64().unwrap());
}

#[test]
fn bad_inputs_exit_nonzero_with_one_line() {
    let bad = [
        common::data("bad/IndexOutOfRange.gltf"),
        common::data("bad/AllIndicesOutOfRange.gltf"),
        common::data("bad/RecursiveNodes.gltf"),
        common::data("bad/BoxWithInfinites.glb"),
        common::data("bad/missingbin/BoxTextured.gltf"),
        common::data("bad/suzanne_draco.glb"),
        common::data("does/not/exist.obj"),
        common::data("../common/mod.rs"),
    ];
    for path in bad {
        let out = cli().args(["blocks", path.to_str().unwrap(), "--backend", "cpu"]).output().unwrap();
        assert!(!out.status.success(), "{}", path.display());
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("mlbvh:")).collect();
        assert_eq!(lines.len(), 1, "{}: {err}", path.display());
        assert!(lines[0].starts_with("mlbvh: error: "), "{err}");
        assert!(!err.contains("panicked") && !err.contains("backtrace"), "{err}");
    }
    let out =
        cli().args(["blocks", "synthetic:10", "--gpu-budget", "1KiB", "--backend", "cpu"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--gpu-budget"));
}

#[test]
fn build_info_verify_and_a_corrupted_block() {
    let dir = std::env::temp_dir().join(format!("mlbvh-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("d.mlbvh");
    let scene = common::data("good/dragon_vrip_res4.ply.gz");
    let r = cli()
        .args([
            "build",
            scene.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--gpu-budget",
            "4MiB",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let j = json_of(&r);
    for key in [
        "triangles",
        "dropped",
        "blocks",
        "references",
        "nodes",
        "sah",
        "file_bytes",
        "peak_gpu_bytes",
        "budget_bytes",
        "backend",
        "seconds",
    ] {
        assert!(j.get(key).is_some(), "build JSON lacks {key}");
    }
    assert_eq!(j["triangles"], 11_102);
    assert_eq!(j["file_bytes"].as_u64().unwrap(), std::fs::metadata(&out).unwrap().len());
    let i = json_of(&cli().args(["info", out.to_str().unwrap(), "--json"]).output().unwrap());
    assert_eq!(i["triangles"], 11_102);
    assert_eq!(i["sah"], j["sah"]);
    assert!(cli().args(["verify", out.to_str().unwrap()]).output().unwrap().status.success());

    // Flip a byte inside the last block: verify names it and fails.
    let f = mlbvh::format::MlbvhFile::open(&out).unwrap();
    let last = f.blocks().len() - 1;
    let at = f.blocks()[last].offset + 40;
    drop(f);
    let mut bytes = std::fs::read(&out).unwrap();
    bytes[at as usize] ^= 0xff;
    std::fs::write(&out, &bytes).unwrap();
    let v = cli().args(["verify", out.to_str().unwrap()]).output().unwrap();
    assert!(!v.status.success());
    let err = String::from_utf8_lossy(&v.stderr);
    assert!(err.contains(&format!("block {last}")), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");

    // Unwritable output and bad input: one line, no file.
    let bad =
        cli().args(["build", scene.to_str().unwrap(), "-o", "/nonexistent-dir/x.mlbvh"]).output().unwrap();
    assert!(!bad.status.success());
    assert_eq!(String::from_utf8_lossy(&bad.stderr).lines().filter(|l| l.starts_with("mlbvh:")).count(), 1);
    let broken = common::data("bad/IndexOutOfRange.gltf");
    let out2 = dir.join("broken.mlbvh");
    let b = cli().args(["build", broken.to_str().unwrap(), "-o", out2.to_str().unwrap()]).output().unwrap();
    assert!(!b.status.success());
    assert!(!out2.exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn trace_writes_a_hit_file_and_refuses_bad_ray_files() {
    let dir = std::env::temp_dir().join(format!("mlbvh-cli-trace-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("d.mlbvh");
    let scene = common::data("good/dragon_vrip_res4.ply.gz");
    assert!(
        cli()
            .args(["build", scene.to_str().unwrap(), "-o", file.to_str().unwrap(), "--backend", "cpu"])
            .output()
            .unwrap()
            .status
            .success()
    );
    let hits = dir.join("h.bin");
    let out = cli()
        .args(["trace", file.to_str().unwrap(), "--random", "20000", "-o", hits.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let j = json_of(&out);
    for key in [
        "rays",
        "hits",
        "mrays_per_s",
        "records",
        "records_skipped",
        "block_uploads",
        "bytes_read",
        "bytes_uploaded",
        "peak_gpu_bytes",
        "backend",
        "seconds",
    ] {
        assert!(j.get(key).is_some(), "trace JSON lacks {key}");
    }
    assert_eq!(j["rays"], 20_000);
    assert_eq!(std::fs::metadata(&hits).unwrap().len(), 20_000 * 16);
    let bytes = std::fs::read(&hits).unwrap();
    let h: Vec<mlbvh::trace::Hit> = bytemuck::pod_collect_to_vec(&bytes);
    assert_eq!(h.iter().filter(|x| x.is_hit()).count() as u64, j["hits"].as_u64().unwrap());
    // The same rays from a ray file give the same hits.
    let f = mlbvh::format::MlbvhFile::open(&file).unwrap();
    let (lo, hi) =
        (glam::Vec3::from_array(f.header().scene_min), glam::Vec3::from_array(f.header().scene_max));
    let rays = mlbvh::trace::random_rays(20_000, lo, hi, 1);
    let rays_file = dir.join("r.bin");
    std::fs::write(&rays_file, bytemuck::cast_slice::<mlbvh::trace::Ray, u8>(&rays)).unwrap();
    let hits2 = dir.join("h2.bin");
    assert!(
        cli()
            .args([
                "trace",
                file.to_str().unwrap(),
                "--rays",
                rays_file.to_str().unwrap(),
                "-o",
                hits2.to_str().unwrap()
            ])
            .output()
            .unwrap()
            .status
            .success()
    );
    assert!(std::fs::read(&hits2).unwrap() == bytes);
    // A ray file that is not a whole number of rays: one line, exit 1.
    std::fs::write(&rays_file, [0u8; 33]).unwrap();
    let bad = cli()
        .args([
            "trace",
            file.to_str().unwrap(),
            "--rays",
            rays_file.to_str().unwrap(),
            "-o",
            hits2.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("multiple of 32") && err.lines().count() == 1, "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn render_writes_png_and_exr_and_refuses_other_extensions() {
    let dir = std::env::temp_dir().join(format!("mlbvh-cli-render-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let scene = common::data("good/dragon_vrip_res4.ply.gz");
    let png = dir.join("d.png");
    let r = cli()
        .args([
            "render",
            scene.to_str().unwrap(),
            "-o",
            png.to_str().unwrap(),
            "--width",
            "64",
            "--height",
            "48",
            "--ao-samples",
            "2",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let bytes = std::fs::read(&png).unwrap();
    assert!(bytes.starts_with(b"\x89PNG"), "not a PNG");
    assert!(dir.join("dragon_vrip_res4.mlbvh").exists(), "the scene is built beside the picture");
    let exr = dir.join("d.exr");
    let r = cli()
        .args([
            "render",
            dir.join("dragon_vrip_res4.mlbvh").to_str().unwrap(),
            "-o",
            exr.to_str().unwrap(),
            "--width",
            "32",
            "--height",
            "24",
            "--shade",
            "depth",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(std::fs::read(&exr).unwrap().starts_with(&[0x76, 0x2f, 0x31, 0x01]), "not an EXR");
    let bad = cli()
        .args(["render", scene.to_str().unwrap(), "-o", dir.join("d.jpg").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert_eq!(String::from_utf8_lossy(&bad.stderr).lines().filter(|l| l.starts_with("mlbvh:")).count(), 1);
    std::fs::remove_dir_all(&dir).ok();
}

/// A file built for GPU budget B traces on the GPU within B (batches shrink
/// to fit); a budget that cannot hold the largest block is refused up
/// front with one line naming both sizes.
#[test]
fn trace_on_the_gpu_within_the_build_budget_and_refuses_one_too_small() {
    if common::gpu().is_none() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("mlbvh-cli-budget-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (file, hits) = (dir.join("d.mlbvh"), dir.join("h.bin"));
    let scene = common::data("good/dragon_vrip_res2.ply.gz");
    let ok = cli()
        .args([
            "build",
            scene.to_str().unwrap(),
            "-o",
            file.to_str().unwrap(),
            "--gpu-budget",
            "4MiB",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let args = [
        "trace",
        file.to_str().unwrap(),
        "--random",
        "300000",
        "-o",
        hits.to_str().unwrap(),
        "--gpu-budget",
        "4MiB",
        // The RAM budget holds the 300k rays' sweep too (some 56 B a ray).
        "--ram-budget",
        "24MiB",
        "--backend",
        "gpu",
        "--json",
    ];
    let out = cli().args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let j = json_of(&out);
    assert_eq!(j["backend"], "gpu");
    assert!(j["peak_gpu_bytes"].as_u64().unwrap() <= 4 << 20, "{j}");
    assert!(j["peak_ram_bytes"].as_u64().unwrap() <= 24 << 20, "{j}");
    // The blocks cannot all stay on the GPU: each is paged in once for the
    // batch and most are evicted again.
    assert_eq!(j["block_uploads"], j["blocks"], "{j}");
    assert!(j["gpu_evictions"].as_u64().unwrap() > 0, "{j}");
    for key in ["top", "cluster", "blocks", "io_wait", "total"] {
        assert!(j["seconds"][key].as_f64().is_some(), "seconds lacks {key}");
    }
    // The bunny as one block needs more than 4 MiB.
    let bunny = common::data("good/bunny.obj");
    let one = dir.join("one.mlbvh");
    assert!(
        cli()
            .args([
                "build",
                bunny.to_str().unwrap(),
                "-o",
                one.to_str().unwrap(),
                "--gpu-budget",
                "64MiB",
                "--backend",
                "cpu"
            ])
            .output()
            .unwrap()
            .status
            .success()
    );
    let bad = cli()
        .args([
            "trace",
            one.to_str().unwrap(),
            "--random",
            "10",
            "-o",
            hits.to_str().unwrap(),
            "--gpu-budget",
            "4MiB",
            "--backend",
            "gpu",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("largest block") && err.contains("minimal ray batch") && err.lines().count() == 1,
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A `.mlbvh` cut short: `info`, `verify`, `trace` and `render` each exit
/// non-zero with one line saying so, cut inside a block or in the last
/// block's padding.
#[test]
fn every_command_refuses_a_truncated_file_with_one_line() {
    let dir = std::env::temp_dir().join(format!("mlbvh-cli-cut-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("d.mlbvh");
    let scene = common::data("good/dragon_vrip_res4.ply.gz");
    let ok = cli()
        .args([
            "build",
            scene.to_str().unwrap(),
            "-o",
            file.to_str().unwrap(),
            "--gpu-budget",
            "4MiB",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let f = mlbvh::format::MlbvhFile::open(&file).unwrap();
    let last = *f.blocks().last().unwrap();
    drop(f);
    let bytes = std::fs::read(&file).unwrap();
    assert!(!last.length.is_multiple_of(4096), "the last block has padding");
    let cut = dir.join("cut.mlbvh");
    let (hits, png) = (dir.join("h.bin"), dir.join("c.png"));
    for len in [last.offset + last.length / 2, last.offset + last.length + 1] {
        std::fs::write(&cut, &bytes[..len as usize]).unwrap();
        let c = cut.to_str().unwrap();
        let runs: [&[&str]; 5] = [
            &["info", c],
            &["info", c, "--json"],
            &["verify", c],
            &["trace", c, "--random", "2000", "-o", hits.to_str().unwrap(), "--backend", "cpu"],
            &[
                "render",
                c,
                "-o",
                png.to_str().unwrap(),
                "--width",
                "16",
                "--height",
                "12",
                "--backend",
                "cpu",
            ],
        ];
        for args in runs {
            let out = cli().args(args).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{args:?} cut to {len}: exit 0; {err}");
            let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("mlbvh:")).collect();
            assert_eq!(lines.len(), 1, "{args:?} cut to {len}: {err}");
            assert!(
                lines[0].starts_with("mlbvh: error: ") && lines[0].contains("truncated"),
                "{args:?} cut to {len}: {err}"
            );
            assert!(!err.contains("panicked"), "{err}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

// ---- Hostile use: outputs, leftovers, unbounded requests, usage errors.

/// A fresh folder of its own for one test.
fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("mlbvh-cli-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Failed, with exactly one line on stderr, an `mlbvh: error:` line.
fn assert_one_error_line(out: &std::process::Output, what: &str) -> String {
    assert!(!out.status.success(), "{what}: exited 0");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(err.lines().count(), 1, "{what}: {err}");
    assert!(err.starts_with("mlbvh: error: "), "{what}: {err}");
    err
}

/// Temporaries of outputs in `dir`: `.NAME.mlbvh-tmp-PID-N`, or the
/// `NAME.tmp-...` form of older versions.
fn temporaries(dir: &std::path::Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.contains(".tmp-") || n.contains(".mlbvh-tmp-"))
        .collect()
}

fn build_small(out: &std::path::Path, scene: &str) {
    let r = cli().args(["build", scene, "-o", out.to_str().unwrap(), "--backend", "cpu"]).output().unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
}

/// An output that is an input under another name (`./x`, a symbolic link,
/// a hard link) is refused with one line, and the input is untouched.
#[cfg(unix)]
#[test]
fn outputs_that_name_an_input_are_refused() {
    let dir = scratch("same");
    let file = dir.join("d.mlbvh");
    build_small(&file, "synthetic:3000");
    let original = std::fs::read(&file).unwrap();
    let rays = dir.join("r.bin");
    std::fs::write(&rays, [0u8; 64]).unwrap();
    let scene = dir.join("bunny.obj");
    std::fs::copy(common::data("good/bunny.obj"), &scene).unwrap();
    let scene_bytes = std::fs::read(&scene).unwrap();
    std::fs::hard_link(&file, dir.join("hard.mlbvh")).unwrap();
    std::os::unix::fs::symlink(&file, dir.join("soft.mlbvh")).unwrap();
    std::fs::hard_link(&file, dir.join("hard.png")).unwrap();
    std::fs::hard_link(&scene, dir.join("scene.png")).unwrap();
    let (f, d) = (file.to_str().unwrap(), dir.to_str().unwrap());
    let dotted = format!("{d}/./d.mlbvh");
    let (hard, soft) = (format!("{d}/hard.mlbvh"), format!("{d}/soft.mlbvh"));
    let (hard_png, scene_png) = (format!("{d}/hard.png"), format!("{d}/scene.png"));
    let (r, s) = (rays.to_str().unwrap(), scene.to_str().unwrap());
    // A glTF's external buffer is an input too.
    for f in ["ClearCoatTest.gltf", "ClearCoatTest.bin"] {
        std::fs::copy(common::data(&format!("good/clearcoat/{f}")), dir.join(f)).unwrap();
    }
    let buffer = std::fs::read(dir.join("ClearCoatTest.bin")).unwrap();
    let (gltf, bin) = (format!("{d}/ClearCoatTest.gltf"), format!("{d}/ClearCoatTest.bin"));
    // An input named like a leftover temporary of the output, which
    // writing the output would remove.
    let temp_named = format!("{d}/h.bin.tmp-77");
    std::fs::write(&temp_named, [0u8; 32]).unwrap();
    let h = format!("{d}/h.bin");
    let copies = format!("copies:2:{s}");
    let cases: Vec<Vec<&str>> = vec![
        vec!["generate", &copies, "-o", s],
        vec!["generate", &copies, "-o", &scene_png],
        vec!["build", &gltf, "-o", &bin, "--backend", "cpu"],
        vec!["trace", f, "--rays", &temp_named, "-o", &h, "--backend", "cpu"],
        vec!["trace", f, "--random", "10", "-o", f],
        vec!["trace", f, "--random", "10", "-o", &dotted],
        vec!["trace", f, "--random", "10", "-o", &hard],
        vec!["trace", f, "--random", "10", "-o", &soft],
        vec!["trace", f, "--rays", r, "-o", r],
        vec!["build", s, "-o", s, "--backend", "cpu"],
        vec!["render", f, "-o", &hard_png, "--width", "8", "--height", "8", "--backend", "cpu"],
        vec!["render", s, "-o", &scene_png, "--width", "8", "--height", "8", "--backend", "cpu"],
    ];
    for args in cases {
        let out = cli().args(&args).output().unwrap();
        assert_one_error_line(&out, &args.join(" "));
        assert!(std::fs::read(&file).unwrap() == original, "{}: the .mlbvh was changed", args.join(" "));
        assert!(std::fs::read(&scene).unwrap() == scene_bytes, "{}: the scene was changed", args.join(" "));
        assert_eq!(std::fs::read(&rays).unwrap(), [0u8; 64], "{}: the ray file was changed", args.join(" "));
        assert!(std::fs::symlink_metadata(dir.join("soft.mlbvh")).unwrap().file_type().is_symlink());
        assert!(
            std::fs::read(dir.join("ClearCoatTest.bin")).unwrap() == buffer,
            "{}: the glTF buffer was changed",
            args.join(" ")
        );
        assert_eq!(std::fs::read(&temp_named).unwrap(), [0u8; 32], "{}", args.join(" "));
        assert_eq!(temporaries(&dir), vec!["h.bin.tmp-77".to_string()], "{}", args.join(" "));
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `build -o` a FIFO, a device node, a folder, a symbolic link, a path
/// ending in a slash, or into a missing folder: one line, nothing replaced,
/// no temporary left.
#[cfg(unix)]
#[test]
fn outputs_that_are_not_regular_files_are_refused() {
    use std::os::unix::fs::FileTypeExt;
    let dir = scratch("special");
    let d = dir.to_str().unwrap();
    let fifo = dir.join("fifo.mlbvh");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    std::fs::create_dir(dir.join("folder.mlbvh")).unwrap();
    std::fs::write(dir.join("target.mlbvh"), b"precious").unwrap();
    std::os::unix::fs::symlink(dir.join("target.mlbvh"), dir.join("link.mlbvh")).unwrap();
    // A device node can be made only as root; the null device is harmless.
    let dev = dir.join("null.mlbvh");
    let have_dev = Command::new("mknod")
        .arg(&dev)
        .args(["c", "1", "3"])
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    let mut outs = vec![
        format!("{d}/fifo.mlbvh"),
        format!("{d}/folder.mlbvh"),
        format!("{d}/folder.mlbvh/"),
        format!("{d}/link.mlbvh"),
        format!("{d}/new.mlbvh/"),
        format!("{d}/missing/x.mlbvh"),
    ];
    if have_dev {
        outs.push(format!("{d}/null.mlbvh"));
    }
    for o in &outs {
        let out = cli().args(["build", "synthetic:500", "-o", o, "--backend", "cpu"]).output().unwrap();
        assert_one_error_line(&out, o);
        assert_eq!(temporaries(&dir), Vec::<String>::new(), "{o}");
    }
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    assert!(dir.join("folder.mlbvh").is_dir());
    assert!(std::fs::symlink_metadata(dir.join("link.mlbvh")).unwrap().file_type().is_symlink());
    assert_eq!(std::fs::read(dir.join("target.mlbvh")).unwrap(), b"precious");
    assert!(!dir.join("new.mlbvh").exists());
    if have_dev {
        assert!(std::fs::symlink_metadata(&dev).unwrap().file_type().is_char_device());
    }
    // The same rules for hit files and pictures.
    let file = dir.join("d.mlbvh");
    build_small(&file, "synthetic:500");
    for o in [format!("{d}/fifo.mlbvh"), format!("{d}/folder.mlbvh"), format!("{d}/link.mlbvh")] {
        let out = cli()
            .args(["trace", file.to_str().unwrap(), "--random", "10", "-o", &o, "--backend", "cpu"])
            .output()
            .unwrap();
        assert_one_error_line(&out, &o);
    }
    std::fs::create_dir(dir.join("folder.png")).unwrap();
    let out = cli()
        .args([
            "render",
            file.to_str().unwrap(),
            "-o",
            &format!("{d}/folder.png"),
            "--width",
            "8",
            "--height",
            "8",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert_one_error_line(&out, "render -o folder.png");
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    assert!(dir.join("folder.png").is_dir());
    assert_eq!(temporaries(&dir), Vec::<String>::new());
    std::fs::remove_dir_all(&dir).ok();
}

/// `render SCENE` builds SCENE into `<stem>.mlbvh` beside the picture: an
/// existing one is not replaced (the message says what to do), and
/// `--mlbvh PATH` names where to build instead.
#[test]
fn render_does_not_replace_an_mlbvh_it_was_not_given() {
    let dir = scratch("render-keep");
    let scene = dir.join("bunny.obj");
    std::fs::copy(common::data("good/bunny.obj"), &scene).unwrap();
    let beside = dir.join("bunny.mlbvh");
    std::fs::write(&beside, b"precious").unwrap();
    let png = dir.join("b.png");
    let args = |extra: &[&str]| {
        let mut a = vec![
            "render",
            scene.to_str().unwrap(),
            "-o",
            png.to_str().unwrap(),
            "--width",
            "16",
            "--height",
            "12",
            "--ao-samples",
            "1",
            "--backend",
            "cpu",
        ];
        a.extend_from_slice(extra);
        cli().args(a).output().unwrap()
    };
    let err = assert_one_error_line(&args(&[]), "render over an existing .mlbvh");
    assert!(err.contains("bunny.mlbvh") && err.contains("--mlbvh"), "{err}");
    // The command it suggests is a whole one (-o is required).
    assert!(err.contains(&format!("mlbvh render {} -o {}", beside.display(), png.display())), "{err}");
    assert_eq!(std::fs::read(&beside).unwrap(), b"precious");
    assert!(!png.exists());
    let elsewhere = dir.join("elsewhere.mlbvh");
    let ok = args(&["--mlbvh", elsewhere.to_str().unwrap()]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    assert!(mlbvh::format::MlbvhFile::open(&elsewhere).is_ok());
    assert_eq!(std::fs::read(&beside).unwrap(), b"precious");
    // --mlbvh may not name the scene or the picture.
    for o in [scene.to_str().unwrap(), png.to_str().unwrap()] {
        assert_one_error_line(&args(&["--mlbvh", o]), o);
    }
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    std::fs::remove_dir_all(&dir).ok();
}

/// Hit files and pictures are written to a temporary and renamed over the
/// old file, not rewritten in place: another hard link to the old file
/// keeps the old bytes (and a failed run would leave the old file whole).
#[test]
fn hits_and_pictures_replace_the_old_file_by_rename() {
    let dir = scratch("rename");
    let file = dir.join("d.mlbvh");
    build_small(&file, "synthetic:2000");
    for (name, args) in [
        ("h.bin", vec!["trace", file.to_str().unwrap(), "--random", "100", "--backend", "cpu"]),
        (
            "p.png",
            vec!["render", file.to_str().unwrap(), "--width", "8", "--height", "8", "--backend", "cpu"],
        ),
        (
            "p.exr",
            vec![
                "render",
                file.to_str().unwrap(),
                "--width",
                "8",
                "--height",
                "8",
                "--shade",
                "depth",
                "--backend",
                "cpu",
            ],
        ),
    ] {
        let out = dir.join(name);
        std::fs::write(&out, b"old").unwrap();
        let other = dir.join(format!("{name}.link"));
        std::fs::hard_link(&out, &other).unwrap();
        let r = cli().args(&args).args(["-o", out.to_str().unwrap()]).output().unwrap();
        assert!(r.status.success(), "{name}: {}", String::from_utf8_lossy(&r.stderr));
        assert!(std::fs::metadata(&out).unwrap().len() > 3, "{name} not written");
        assert_eq!(std::fs::read(&other).unwrap(), b"old", "{name} was rewritten in place");
    }
    assert_eq!(temporaries(&dir), Vec::<String>::new());
    std::fs::remove_dir_all(&dir).ok();
}

#[cfg(unix)]
fn wait_for_temporary(dir: &std::path::Path, child: &mut std::process::Child) {
    let t = std::time::Instant::now();
    while temporaries(dir).is_empty() {
        assert!(child.try_wait().unwrap().is_none(), "the build ended before it could be stopped");
        assert!(t.elapsed().as_secs() < 120, "no temporary file appeared");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // Well inside the build, past the signal handler's installation.
    std::thread::sleep(std::time::Duration::from_millis(300));
}

/// A build stopped by SIGTERM, SIGINT or SIGHUP removes its temporary and
/// exits 128 + the signal; one killed by SIGKILL leaves it, and the next
/// build of the same output removes it.
#[cfg(unix)]
#[test]
fn a_stopped_build_leaves_no_temporary_file() {
    let dir = scratch("signals");
    let out = dir.join("big.mlbvh");
    let big = || {
        cli()
            .args(["build", "synthetic:2000000", "-o", out.to_str().unwrap(), "--backend", "cpu"])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    for sig in [libc::SIGTERM, libc::SIGINT, libc::SIGHUP] {
        let mut child = big();
        wait_for_temporary(&dir, &mut child);
        assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(128 + sig), "signal {sig}: {status:?}");
        assert_eq!(temporaries(&dir), Vec::<String>::new(), "signal {sig}");
        assert!(!out.exists());
    }
    let mut child = big();
    wait_for_temporary(&dir, &mut child);
    child.kill().unwrap();
    child.wait().unwrap();
    let left = temporaries(&dir);
    assert_eq!(left.len(), 1, "SIGKILL leaves its temporary");
    let next = cli()
        .args(["build", "synthetic:1000", "-o", out.to_str().unwrap(), "--backend", "cpu"])
        .output()
        .unwrap();
    assert!(next.status.success(), "{}", String::from_utf8_lossy(&next.stderr));
    assert_eq!(temporaries(&dir), Vec::<String>::new(), "the next build removes it");
    let err = String::from_utf8_lossy(&next.stderr);
    assert!(
        err.lines().any(|l| l == format!("notice: removed stale temporary {}", dir.join(&left[0]).display())),
        "{err}"
    );
    assert!(mlbvh::format::MlbvhFile::open(&out).is_ok());
    std::fs::remove_dir_all(&dir).ok();
}

/// Runs the CLI with its address space capped at `bytes`.
#[cfg(unix)]
fn capped(bytes: u64, args: &[&str]) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    let mut c = cli();
    c.args(args);
    unsafe {
        c.pre_exec(move || {
            let lim = libc::rlimit { rlim_cur: bytes, rlim_max: bytes };
            if libc::setrlimit(libc::RLIMIT_AS, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    c.output().unwrap()
}

/// `trace --random N` and `render --ao-samples N` stream their rays in
/// batches: memory follows the batch, not N (here far more rays than the
/// cap holds at once), and the hits are those of one big trace.
#[cfg(unix)]
#[test]
fn big_requests_run_in_bounded_memory() {
    let dir = scratch("bounded");
    let file = dir.join("s.mlbvh");
    build_small(&file, "synthetic:1000");
    // Past what the cap holds at once (12M rays are 384 MB, their hits
    // 192 MB), well above what a batch needs.
    let cap = 512 << 20;
    let hits = dir.join("h.bin");
    let n = 12_000_000u64;
    let out = capped(
        cap,
        &[
            "trace",
            file.to_str().unwrap(),
            "--random",
            &n.to_string(),
            "-o",
            hits.to_str().unwrap(),
            "--backend",
            "cpu",
            "--json",
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(json_of(&out)["rays"], n);
    assert_eq!(std::fs::metadata(&hits).unwrap().len(), n * 16);
    std::fs::remove_file(&hits).ok();
    let png = dir.join("ao.png");
    // The dragon at 160x120 shades some 3,600 pixels: 14.7M AO rays at
    // the most samples (4096).
    let dragon = dir.join("d.mlbvh");
    build_small(&dragon, common::data("good/dragon_vrip_res4.ply.gz").to_str().unwrap());
    let out = capped(
        cap,
        &[
            "render",
            dragon.to_str().unwrap(),
            "-o",
            png.to_str().unwrap(),
            "--width",
            "160",
            "--height",
            "120",
            "--ao-samples",
            "4096",
            "--backend",
            "cpu",
            "--json",
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        json_of(&out)["ao_rays"].as_u64().unwrap() >= 12_000_000,
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `--random N` in batches gives the hits of the same rays traced at once.
#[test]
fn random_rays_in_batches_give_the_same_hits() {
    let dir = scratch("batches");
    let file = dir.join("s.mlbvh");
    build_small(&file, "synthetic:5000");
    let f = mlbvh::format::MlbvhFile::open(&file).unwrap();
    let (lo, hi) =
        (glam::Vec3::from_array(f.header().scene_min), glam::Vec3::from_array(f.header().scene_max));
    let rays = dir.join("r.bin");
    std::fs::write(
        &rays,
        bytemuck::cast_slice::<mlbvh::trace::Ray, u8>(&mlbvh::trace::random_rays(10_000, lo, hi, 7)),
    )
    .unwrap();
    let (a, b) = (dir.join("a.bin"), dir.join("b.bin"));
    let ra = cli()
        .args([
            "trace",
            file.to_str().unwrap(),
            "--random",
            "10000",
            "--seed",
            "7",
            "--batch",
            "999",
            "-o",
            a.to_str().unwrap(),
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(ra.status.success(), "{}", String::from_utf8_lossy(&ra.stderr));
    let rb = cli()
        .args([
            "trace",
            file.to_str().unwrap(),
            "--rays",
            rays.to_str().unwrap(),
            "--batch",
            "4096",
            "-o",
            b.to_str().unwrap(),
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(rb.status.success(), "{}", String::from_utf8_lossy(&rb.stderr));
    let ha = std::fs::read(&a).unwrap();
    assert_eq!(ha.len(), 10_000 * 16);
    assert!(ha == std::fs::read(&b).unwrap());
    std::fs::remove_dir_all(&dir).ok();
}

/// Numbers a small command line turns into unbounded or silently changed
/// work: refused with one line naming the option.
#[cfg(unix)]
#[test]
fn out_of_range_numbers_are_refused_with_one_line() {
    let dir = scratch("numbers");
    let file = dir.join("s.mlbvh");
    build_small(&file, "synthetic:1000");
    let (f, o) = (file.to_str().unwrap(), dir.join("o.bin"));
    let o = o.to_str().unwrap();
    let png = dir.join("o.png");
    let png = png.to_str().unwrap();
    let mlbvh_out = dir.join("x.mlbvh");
    let m = mlbvh_out.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["build", "synthetic:1000", "-o", m, "--gpu-budget", "99999999999999999999GiB"], "--gpu-budget"),
        (vec!["build", "synthetic:1000", "-o", m, "--gpu-budget", "18446744073709551616"], "--gpu-budget"),
        (vec!["trace", f, "--random", "10", "-o", o, "--ram-budget", "20000000TiB"], "--ram-budget"),
        (vec!["build", "synthetic:5000000000", "-o", m], "synthetic:5000000000"),
        (vec!["build", "synthetic:99999999999999999999999", "-o", m], "synthetic:"),
        (vec!["build", "synthetic:10:1:2", "-o", m], "synthetic:10:1:2"),
        (vec!["build", "synthetic:-5", "-o", m], "synthetic:-5"),
        (vec!["build", "synthetic:abc", "-o", m], "synthetic:abc"),
        (vec!["build", "synthetic:", "-o", m], "synthetic:"),
        (vec!["build", "synthetic:10:x", "-o", m], "synthetic:10:x"),
        (vec!["build", "synthetic:10:-1", "-o", m], "synthetic:10:-1"),
        (vec!["blocks", "synthetic:4294967296"], "synthetic:4294967296"),
        (vec!["build", "synthetic:1000", "-o", m, "--leaf-size", "0"], "--leaf-size"),
        (
            vec!["build", "synthetic:1000", "-o", m, "--gpu-budget", "1MiB", "--backend", "cpu"],
            "--gpu-budget",
        ),
        // A ray "file" that never ends.
        (vec!["trace", f, "--rays", "/dev/zero", "-o", o, "--backend", "cpu"], "device"),
        // 160 TB of hits: refused before tracing, not at the disk's end.
        (vec!["trace", f, "--random", "10000000000000", "-o", o, "--backend", "cpu"], "free"),
        (vec!["trace", f, "--random", "10", "-o", o, "--batch", "0"], "batch"),
        (vec!["trace", f, "--random", "10", "-o", o, "--batch", "1099511627776"], "batch"),
        (vec!["render", f, "-o", png, "--width", "100000000"], "width"),
        (vec!["render", f, "-o", png, "--width", "0"], "width"),
        (vec!["render", f, "-o", png, "--ao-samples", "0"], "ao-samples"),
        (
            vec![
                "render",
                f,
                "-o",
                png,
                "--ao-samples",
                "4097",
                "--width",
                "8",
                "--height",
                "8",
                "--backend",
                "cpu",
            ],
            "ao-samples",
        ),
        (vec!["render", f, "-o", png, "--camera", "eye=0,0,5,at=0,0,0,fov=nan"], "camera"),
        (vec!["render", f, "-o", png, "--camera", "eye=nan,0,5,at=0,0,0,fov=40"], "camera"),
        (vec!["render", f, "-o", png, "--camera", "eye=1e-30,0,0,at=0,0,0,fov=40"], "camera"),
    ];
    for (args, names) in cases {
        let out = capped(2 << 30, &args);
        let what = args.join(" ");
        assert!(!out.status.success(), "{what}: exited 0");
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert_eq!(err.lines().count(), 1, "{what}: {err}");
        assert!(err.starts_with("mlbvh: error: ") && err.contains(names), "{what}: {err}");
        assert!(
            !mlbvh_out.exists() && !std::path::Path::new(o).exists() && !std::path::Path::new(png).exists(),
            "{what} wrote a file"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Usage errors (clap's) are one line and exit 2, like the README says;
/// `--help` and `--version` still print in full and exit 0.
#[test]
fn usage_errors_are_one_line_and_help_is_whole() {
    for args in [
        vec!["build", "synthetic:10", "-o", "x.mlbvh", "--foo"],
        vec!["build", "synthetic:10"],
        vec!["trace"],
        vec!["render", "x.mlbvh", "-o", "x.png", "--width", "abc"],
        vec!["render", "x.mlbvh", "-o", "x.png", "--shade", "shiny"],
        vec!["frobnicate"],
        vec![],
    ] {
        let out = cli().args(&args).output().unwrap();
        let what = args.join(" ");
        assert_eq!(out.status.code(), Some(2), "{what}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.lines().count(), 1, "{what}: {err}");
        assert!(err.starts_with("mlbvh: error: ") && err.contains("--help"), "{what}: {err}");
        if let Some(sub) = args.first().filter(|s| **s != "frobnicate") {
            assert!(err.contains(&format!("mlbvh {sub} --help")), "{what}: {err}");
        }
    }
    for args in [vec!["--help"], vec!["--version"], vec!["build", "--help"], vec!["help", "trace"]] {
        let out = cli().args(&args).output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{args:?}");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("mlbvh"), "{args:?}: {text}");
        if args != ["--version"] {
            assert!(text.lines().count() > 3, "{args:?}: {text}");
        }
    }
}

/// The README's main command, as written there, runs twice in a row in a
/// fresh folder (on the small dragon and the CPU backend, for time): the
/// second run replaces the two files it names and nothing else.
#[test]
fn the_readme_command_runs_twice() {
    let readme =
        std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let line = readme
        .lines()
        .find(|l| l.starts_with("cargo run --release --example mlbvh -- render "))
        .expect("the README's render command");
    let args: Vec<&str> = line.split_once(" -- ").unwrap().1.split_whitespace().collect();
    let dir = scratch("readme");
    let small = common::data("good/dragon_vrip_res4.ply.gz");
    let args: Vec<String> =
        args.iter()
            .map(|a| {
                if a.starts_with("tests/data/") { small.to_str().unwrap().to_string() } else { a.to_string() }
            })
            .collect();
    for run in 0..2 {
        let out = cli()
            .current_dir(&dir)
            .args(&args)
            .args(["--backend", "cpu", "--width", "64", "--height", "48"])
            .output()
            .unwrap();
        assert!(out.status.success(), "run {run}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let mut made: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    made.sort();
    assert_eq!(made, ["dragon.mlbvh", "dragon.png"], "the command wrote other files");
    std::fs::remove_dir_all(&dir).ok();
}

// ---- Review of the hostile-input fixes: what an output may replace,
// triangle caps, stale temporaries, signals, small options.

/// The ClearCoat glTF's JSON with its one buffer's `uri` set to `uri`.
fn clearcoat_json(uri: &str) -> Vec<u8> {
    let mut j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(common::data("good/clearcoat/ClearCoatTest.gltf")).unwrap())
            .unwrap();
    j["buffers"][0]["uri"] = serde_json::Value::String(uri.into());
    serde_json::to_vec(&j).unwrap()
}

/// A `.glb` of one JSON chunk (no BIN chunk): every buffer is external.
fn glb_of(json: &[u8]) -> Vec<u8> {
    let mut chunk = json.to_vec();
    while !chunk.len().is_multiple_of(4) {
        chunk.push(b' ');
    }
    let mut v = Vec::new();
    v.extend_from_slice(b"glTF");
    v.extend_from_slice(&2u32.to_le_bytes());
    v.extend_from_slice(&(12 + 8 + chunk.len() as u32).to_le_bytes());
    v.extend_from_slice(&(chunk.len() as u32).to_le_bytes());
    v.extend_from_slice(b"JSON");
    v.extend_from_slice(&chunk);
    v
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// An output that is a buffer file a glTF load read (however the scene
/// names it: from a `.glb`, from a gzipped `.gltf` not named `.gz`, through
/// a backslash) is refused with one line by `build -o`, `render -o` and
/// `render --mlbvh`, and the buffer is left as it was.
#[test]
fn outputs_that_are_a_gltf_buffer_as_loaded_are_refused() {
    let dir = scratch("buffers");
    let d = dir.to_str().unwrap().to_string();
    let bin = std::fs::read(common::data("good/clearcoat/ClearCoatTest.bin")).unwrap();
    std::fs::create_dir(dir.join("sub")).unwrap();
    for b in ["ext.bin", "ext3.bin", "sub/ext2.bin", "buf.png"] {
        std::fs::write(dir.join(b), &bin).unwrap();
    }
    std::fs::write(dir.join("scene.glb"), glb_of(&clearcoat_json("ext.bin"))).unwrap();
    std::fs::write(dir.join("gz.gltf"), gzip(&clearcoat_json("ext3.bin"))).unwrap();
    std::fs::write(dir.join("bs.gltf"), clearcoat_json("sub\\ext2.bin")).unwrap();
    std::fs::write(dir.join("png.glb"), glb_of(&clearcoat_json("buf.png"))).unwrap();
    let p = |n: &str| format!("{d}/{n}");
    let small = ["--width", "8", "--height", "8", "--ao-samples", "1", "--backend", "cpu"];
    let mut cases: Vec<Vec<String>> = Vec::new();
    for (scene, buffer) in [("scene.glb", "ext.bin"), ("gz.gltf", "ext3.bin"), ("bs.gltf", "sub/ext2.bin")] {
        cases.push(vec!["build".into(), p(scene), "-o".into(), p(buffer), "--backend".into(), "cpu".into()]);
        let mut r = vec!["render".into(), p(scene), "-o".into(), p("pic.png"), "--mlbvh".into(), p(buffer)];
        r.extend(small.iter().map(|s| s.to_string()));
        cases.push(r);
    }
    let mut r =
        vec!["render".into(), p("png.glb"), "-o".into(), p("buf.png"), "--mlbvh".into(), p("x.mlbvh")];
    r.extend(small.iter().map(|s| s.to_string()));
    cases.push(r);
    // The scenes do load: each buffer is read (and so refused as an output).
    let ok =
        cli().args(["build", &p("scene.glb"), "-o", &p("ok.mlbvh"), "--backend", "cpu"]).output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    std::fs::remove_file(dir.join("ok.mlbvh")).unwrap();
    for args in &cases {
        let what = args.join(" ");
        let out = cli().args(args).output().unwrap();
        let err = assert_one_error_line(&out, &what);
        assert!(err.contains("names the input"), "{what}: {err}");
        for b in ["ext.bin", "ext3.bin", "sub/ext2.bin", "buf.png"] {
            assert!(std::fs::read(dir.join(b)).unwrap() == bin, "{what}: {b} was changed");
        }
        assert!(!dir.join("pic.png").exists() && !dir.join("x.mlbvh").exists(), "{what}: wrote an output");
        assert_eq!(temporaries(&dir), Vec::<String>::new(), "{what}");
        assert_eq!(temporaries(&dir.join("sub")), Vec::<String>::new(), "{what}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A small gzip member of `n` bytes of `unit` repeated.
fn gz_member(unit: &[u8], n: usize) -> Vec<u8> {
    gzip(&unit.repeat(n / unit.len()))
}

/// A gzip bomb (a small `.gltf.gz` whose JSON is hundreds of MB of `0,`)
/// through `build` fails with one line, quickly, within 1 GiB of address
/// space: the load's gzip guard applies before anything else reads it.
#[cfg(unix)]
#[test]
fn a_gzip_bomb_gltf_fails_quickly_in_bounded_memory() {
    let dir = scratch("bomb");
    let mut bomb = gzip(br#"{"asset":{"version":"2.0"},"extras":[0"#);
    let body = gz_member(b",0", 16 << 20);
    for _ in 0..24 {
        bomb.extend_from_slice(&body);
    }
    bomb.extend_from_slice(&gzip(b"]}"));
    assert!(bomb.len() < 600_000, "{} bytes", bomb.len());
    let path = dir.join("bomb.gltf.gz");
    std::fs::write(&path, &bomb).unwrap();
    let out = dir.join("o.mlbvh");
    let t = std::time::Instant::now();
    let r =
        capped(1 << 30, &["build", path.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "cpu"]);
    let secs = t.elapsed().as_secs_f64();
    let err = assert_one_error_line(&r, "build bomb.gltf.gz");
    assert!(err.contains("gzip"), "{err}");
    assert!(secs < 5.0, "took {secs:.1} s");
    assert!(!out.exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// `--max-triangles` caps what `build`, `render` and `blocks` load, a
/// synthetic scene included; the default follows physical memory, so a
/// glTF of a few hundred bytes asking for 2^32 − 1 triangles is refused.
/// The message names the count, the cap and the flag.
#[test]
fn max_triangles_caps_every_scene_load() {
    let dir = scratch("maxtri");
    let d = dir.to_str().unwrap();
    let (m, png) = (format!("{d}/o.mlbvh"), format!("{d}/o.png"));
    let bunny = common::data("good/bunny.obj");
    let gltf = common::data("good/clearcoat/ClearCoatTest.gltf");
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (
            vec!["build", "synthetic:1000", "-o", &m, "--max-triangles", "999"],
            vec!["1000", "999", "--max-triangles"],
        ),
        (vec!["blocks", "synthetic:1000", "--max-triangles", "10"], vec!["1000", "10", "--max-triangles"]),
        (
            vec!["render", "synthetic:1000", "-o", &png, "--max-triangles", "10"],
            vec!["1000", "10", "--max-triangles"],
        ),
        (
            vec!["build", bunny.to_str().unwrap(), "-o", &m, "--max-triangles", "100"],
            vec!["100", "--max-triangles"],
        ),
        (vec!["blocks", gltf.to_str().unwrap(), "--max-triangles", "10"], vec!["10", "--max-triangles"]),
        (
            vec!["render", gltf.to_str().unwrap(), "-o", &png, "--max-triangles", "10"],
            vec!["10", "--max-triangles"],
        ),
        (vec!["build", "synthetic:10", "-o", &m, "--max-triangles", "0"], vec!["--max-triangles"]),
        (vec!["build", "synthetic:10", "-o", &m, "--max-triangles", "4294967296"], vec!["--max-triangles"]),
    ];
    for (args, names) in cases {
        let what = args.join(" ");
        let out = cli().args(&args).args(["--backend", "cpu"]).output().unwrap();
        let err = assert_one_error_line(&out, &what);
        for n in names {
            assert!(err.contains(n), "{what}: {n:?} not in {err}");
        }
        assert!(
            !std::path::Path::new(&m).exists() && !std::path::Path::new(&png).exists(),
            "{what} wrote a file"
        );
    }
    // Within the cap: loads.
    let ok = cli()
        .args(["build", "synthetic:1000", "-o", &m, "--max-triangles", "1000", "--backend", "cpu"])
        .output()
        .unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    std::fs::remove_file(&m).unwrap();
    // A few hundred bytes asking for 2^32 - 1 triangles (one primitive of
    // that many index triples), under the default cap.
    let max = u32::MAX as u64;
    let tiny = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"indices":1}}]}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}},
                     {{"bufferView":1,"componentType":5125,"count":{},"type":"SCALAR"}}],
        "bufferViews":[{{"buffer":0,"byteLength":36}},{{"buffer":0,"byteOffset":36,"byteLength":{}}}],
        "buffers":[{{"byteLength":{}}}]}}"#,
        3 * max,
        12 * max,
        36 + 12 * max
    );
    assert!(tiny.len() < 1000);
    let path = dir.join("tiny.gltf");
    std::fs::write(&path, &tiny).unwrap();
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let mem_kib: u64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0);
    if mem_kib > 0 && mem_kib < (256 << 20) {
        let out = capped(2 << 30, &["build", path.to_str().unwrap(), "-o", &m, "--backend", "cpu"]);
        let err = assert_one_error_line(&out, "build tiny.gltf");
        assert!(err.contains(&max.to_string()) && err.contains("--max-triangles"), "{err}");
        let out = capped(2 << 30, &["blocks", path.to_str().unwrap(), "--backend", "cpu"]);
        let err = assert_one_error_line(&out, "blocks tiny.gltf");
        assert!(err.contains("--max-triangles"), "{err}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `render synthetic:N` builds the scene like `build` does (into
/// `synthetic-N.mlbvh` beside the picture) and renders it.
#[test]
fn render_takes_a_synthetic_scene() {
    let dir = scratch("render-synth");
    let png = dir.join("s.png");
    let r = cli()
        .args([
            "render",
            "synthetic:2000",
            "-o",
            png.to_str().unwrap(),
            "--width",
            "16",
            "--height",
            "12",
            "--ao-samples",
            "1",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    assert!(mlbvh::format::MlbvhFile::open(dir.join("synthetic-2000.mlbvh")).is_ok());
    std::fs::remove_dir_all(&dir).ok();
}

/// A folder whose file system reports no size (tmpfs `size=0`: 0 total
/// blocks, 0 available) is no reason to refuse a hit file. Needs root to
/// mount; skipped otherwise.
#[cfg(target_os = "linux")]
#[test]
fn a_file_system_of_unknown_size_is_not_full() {
    let dir = scratch("sizeless");
    let mnt = dir.join("mnt");
    std::fs::create_dir(&mnt).unwrap();
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=0", "tmpfs"])
        .arg(&mnt)
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        eprintln!("SKIPPED a_file_system_of_unknown_size_is_not_full (cannot mount a tmpfs)");
        std::fs::remove_dir_all(&dir).ok();
        return;
    }
    let file = dir.join("s.mlbvh");
    build_small(&file, "synthetic:1000");
    let hits = mnt.join("h.bin");
    let r = cli()
        .args([
            "trace",
            file.to_str().unwrap(),
            "--random",
            "1000",
            "-o",
            hits.to_str().unwrap(),
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    let ok = r.status.success();
    let len = std::fs::metadata(&hits).map(|m| m.len()).ok();
    Command::new("umount").arg(&mnt).status().unwrap();
    assert!(ok, "{}", String::from_utf8_lossy(&r.stderr));
    assert_eq!(len, Some(16_000));
    std::fs::remove_dir_all(&dir).ok();
}

/// A stale temporary that a write removes is named on stderr, one notice
/// line each; a user's file that only looks like one is kept.
#[test]
fn removed_stale_temporaries_are_named() {
    let dir = scratch("notice");
    let out = dir.join("o.mlbvh");
    // As an older mlbvh left it: the header room, zeros.
    let legacy = dir.join("o.mlbvh.tmp-4242");
    std::fs::write(&legacy, vec![0u8; 8192]).unwrap();
    let user = dir.join("o.mlbvh.tmp-2024-06");
    std::fs::write(&user, b"my notes").unwrap();
    let r = cli()
        .args(["build", "synthetic:1000", "-o", out.to_str().unwrap(), "--backend", "cpu"])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let err = String::from_utf8_lossy(&r.stderr);
    let notices: Vec<&str> =
        err.lines().filter(|l| l.starts_with("notice: removed stale temporary")).collect();
    assert_eq!(notices, [format!("notice: removed stale temporary {}", legacy.display())], "{err}");
    assert!(!legacy.exists());
    assert_eq!(std::fs::read(&user).unwrap(), b"my notes");
    std::fs::remove_dir_all(&dir).ok();
}

/// A PLY grid of `2 q²` triangles.
fn grid_ply(path: &std::path::Path, q: u32) {
    let mut v = format!("ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n", (q + 1) * (q + 1), 2 * q * q).into_bytes();
    for j in 0..=q {
        for i in 0..=q {
            for c in [
                i as f32 / q as f32,
                j as f32 / q as f32,
                0.05 * (i as f32 * 0.1).sin() * (j as f32 * 0.13).cos(),
            ] {
                v.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    for j in 0..q {
        for i in 0..q {
            let a = j * (q + 1) + i;
            for t in [[a, a + 1, a + q + 2], [a, a + q + 2, a + q + 1]] {
                v.push(3);
                for k in t {
                    v.extend_from_slice(&(k as i32).to_le_bytes());
                }
            }
        }
    }
    std::fs::write(path, v).unwrap();
}

/// Sends `sig` and checks the one line and the exit code.
#[cfg(unix)]
fn stop(child: std::process::Child, sig: i32) -> String {
    assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(128 + sig), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("mlbvh:")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    assert!(lines[0].starts_with("mlbvh: error: stopped by SIG"), "{err}");
    lines[0].to_string()
}

/// `trace` and `render SCENE` stopped by SIGTERM remove their temporaries
/// (render: the picture's and the .mlbvh's while it builds; the picture's
/// after the .mlbvh is committed, which stays) and say what is true.
#[cfg(unix)]
#[test]
fn a_stopped_trace_or_render_leaves_no_temporary_file() {
    use std::process::Stdio;
    let dir = scratch("signals2");
    let file = dir.join("s.mlbvh");
    build_small(&file, "synthetic:1000");
    let hits = dir.join("h.bin");
    let mut child = cli()
        .args([
            "trace",
            file.to_str().unwrap(),
            "--random",
            "400000000",
            "-o",
            hits.to_str().unwrap(),
            "--backend",
            "cpu",
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_temporary(&dir, &mut child);
    let line = stop(child, libc::SIGTERM);
    assert_eq!(temporaries(&dir), Vec::<String>::new(), "trace: {line}");
    assert!(!hits.exists());

    // Stopped while it builds: two temporaries, both removed, nothing kept.
    let scene = dir.join("grid.ply");
    grid_ply(&scene, 700);
    let png = dir.join("g.png");
    let built = dir.join("grid.mlbvh");
    let render = |scene: &std::path::Path| {
        cli()
            .args([
                "render",
                scene.to_str().unwrap(),
                "-o",
                png.to_str().unwrap(),
                "--ao-samples",
                "4096",
                "--backend",
                "cpu",
            ])
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut child = render(&scene);
    let t = std::time::Instant::now();
    while temporaries(&dir).len() < 2 {
        assert!(child.try_wait().unwrap().is_none(), "the render ended before it could be stopped");
        assert!(t.elapsed().as_secs() < 120, "no two temporaries appeared: {:?}", temporaries(&dir));
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert!(!built.exists(), "the build was done before it could be stopped");
    let line = stop(child, libc::SIGTERM);
    assert_eq!(temporaries(&dir), Vec::<String>::new(), "render (building): {line}");
    assert!(!built.exists() && !png.exists(), "{line}");

    // Stopped while it traces: the .mlbvh is committed and stays; the
    // message does not say that nothing was written.
    let bunny = dir.join("bunny.obj");
    std::fs::copy(common::data("good/bunny.obj"), &bunny).unwrap();
    let built = dir.join("bunny.mlbvh");
    let mut child = render(&bunny);
    let t = std::time::Instant::now();
    while !built.exists() {
        assert!(child.try_wait().unwrap().is_none(), "the render ended before it could be stopped");
        assert!(t.elapsed().as_secs() < 120, "no .mlbvh appeared");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    assert_eq!(temporaries(&dir).len(), 1, "the picture's temporary");
    let line = stop(child, libc::SIGTERM);
    assert!(!line.contains("no output written"), "{line}");
    assert_eq!(temporaries(&dir), Vec::<String>::new(), "render (tracing): {line}");
    assert!(!png.exists());
    mlbvh::format::MlbvhFile::open(&built).unwrap().verify().unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

/// `--cut` and `--top` choose the block boundaries and the top level:
/// every choice builds a file that verifies, the SAH cut and SAH top beat
/// the Morton cut and the LBVH on the building (SAH is deterministic),
/// and a bad value is one usage line.
#[test]
fn cut_and_top_choose_and_are_checked() {
    let dir = std::env::temp_dir().join(format!("mlbvh-cli-cut-top-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let build = |extra: &[&str]| {
        let out = dir.join(format!("b{}.mlbvh", extra.join("-")));
        let mut args =
            vec!["build", "architecture:60000", "-o", out.to_str().unwrap(), "--gpu-budget", "4MiB"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--backend", "cpu", "--json"]);
        let o = cli().args(&args).output().unwrap();
        assert!(o.status.success(), "{extra:?}: {}", String::from_utf8_lossy(&o.stderr));
        let v = cli().args(["verify", out.to_str().unwrap()]).output().unwrap();
        assert!(v.status.success(), "{extra:?}: {}", String::from_utf8_lossy(&v.stderr));
        json_of(&o)["sah"].as_f64().unwrap()
    };
    let sah = build(&[]);
    assert_eq!(sah, build(&["--cut", "sah", "--top", "sah"]));
    assert!(sah < build(&["--cut", "morton"]), "SAH cut not better than Morton cells");
    assert!(sah <= build(&["--top", "lbvh"]), "SAH top level worse than the LBVH");
    let bad = cli().args(["build", "architecture:10", "-o", "x.mlbvh", "--cut", "median"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.lines().count() == 1 && err.contains("sah or morton"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `build --ram-budget`: the scene file streamed and the blocks spilled
/// past half the budget, the same file as a whole build, no scratch left;
/// a bad size is one line.
#[test]
fn build_with_a_ram_budget_streams_spills_and_writes_the_same_file() {
    // The RAM-bounded path on a scene large against tight budgets: 2M
    // triangles (a generated PLY of ten dragons), an 8 MiB GPU budget and
    // 64 MiB of RAM, where the in-memory build would take some 300 MB.
    let dir = scratch("ram-budget");
    let ply = dir.join("ten.ply");
    let spec = format!("copies:10:1:{}", common::data("good/dragon_vrip_res2.ply.gz").display());
    let made = cli().args(["generate", &spec, "-o", ply.to_str().unwrap()]).output().unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let (a, b) = (dir.join("whole.mlbvh"), dir.join("bounded.mlbvh"));
    let args = |out: &std::path::Path| {
        [
            ply.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--gpu-budget",
            "8MiB",
            "--backend",
            "cpu",
            "--json",
        ]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>()
    };
    let whole = cli().arg("build").args(args(&a)).output().unwrap();
    assert!(whole.status.success(), "{}", String::from_utf8_lossy(&whole.stderr));
    let w = json_of(&whole);
    assert_eq!(
        (w["triangles"].as_u64(), w["spilled_bytes"].as_u64(), w["sort_runs"].as_u64()),
        (Some(2_025_200), Some(0), Some(1))
    );
    let bounded = cli().arg("build").args(args(&b)).args(["--ram-budget", "64MiB"]).output().unwrap();
    assert!(bounded.status.success(), "{}", String::from_utf8_lossy(&bounded.stderr));
    let j = json_of(&bounded);
    assert_eq!(j["spilled_bytes"], 40 * 2_025_200);
    assert_eq!(j["run_bytes"], 48 * 2_025_200);
    assert!(j["sort_runs"].as_u64().unwrap() > 2, "{j}");
    assert_eq!(
        (j["blocks"].clone(), j["references"].clone()),
        (w["blocks"].clone(), w["references"].clone())
    );
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "files differ");
    assert_eq!(temporaries(&dir), Vec::<String>::new());
    // The same hits from a trace within a few MiB of RAM as from one with
    // the default budget.
    let trace = |file: &std::path::Path, hits: &std::path::Path, budget: Option<&str>| {
        let mut c = cli();
        c.args(["trace", file.to_str().unwrap(), "--random", "100000", "--backend", "cpu", "-o"]).arg(hits);
        if let Some(b) = budget {
            c.args(["--ram-budget", b]);
        }
        let out = c.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        std::fs::read(hits).unwrap()
    };
    let free = trace(&a, &dir.join("a.hits"), None);
    assert!(free == trace(&b, &dir.join("b.hits"), Some("4MiB")), "hits differ");
    // A budget that cannot hold a pass over the scene is one error line
    // (after the load's notes) naming it.
    let small = cli().arg("build").args(args(&b)).args(["--ram-budget", "1MiB"]).output().unwrap();
    let e = String::from_utf8_lossy(&small.stderr);
    let errors: Vec<&str> = e.lines().filter(|l| l.contains("error")).collect();
    assert!(!small.status.success() && errors.len() == 1 && errors[0].contains("RAM budget"), "{e}");
    let bad = cli().arg("build").args(args(&b)).args(["--ram-budget", "lots"]).output().unwrap();
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && e.lines().count() == 1 && e.contains("--ram-budget"), "{e}");
    assert_eq!(temporaries(&dir), Vec::<String>::new());
    std::fs::remove_dir_all(&dir).ok();
}

/// A full disk under a streamed build: a 4 MiB tmpfs as the scratch
/// folder, where the sorted runs (48 bytes a triangle) of a 2M-triangle
/// scene cannot fit. The build exits non-zero with one error line naming
/// the scratch file and the full disk, and leaves nothing in either
/// folder. Needs root to mount the tmpfs (CI runs as root); elsewhere it
/// says so and checks nothing.
#[cfg(target_os = "linux")]
#[test]
fn a_full_scratch_disk_is_one_clear_error_and_leaves_nothing() {
    let dir = scratch("full-disk");
    let small = dir.join("small");
    std::fs::create_dir_all(&small).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=4m", "tmpfs", small.to_str().unwrap()])
        .output()
        .is_ok_and(|o| o.status.success());
    if !mounted {
        eprintln!("skipped: cannot mount a tmpfs here (not root?)");
        std::fs::remove_dir_all(&dir).ok();
        return;
    }
    let out = dir.join("out.mlbvh");
    let o = cli()
        .args(["build", "synthetic:2000000", "-o", out.to_str().unwrap(), "--gpu-budget", "8MiB"])
        .args(["--backend", "cpu", "--ram-budget", "32MiB", "--scratch", small.to_str().unwrap()])
        .output()
        .unwrap();
    let entries = |d: &std::path::Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let left = entries(&small);
    let umount = std::process::Command::new("umount").arg(&small).status();
    let e = String::from_utf8_lossy(&o.stderr);
    let errors: Vec<&str> = e.lines().filter(|l| l.contains("error")).collect();
    assert!(!o.status.success(), "{e}");
    assert!(errors.len() == 1 && errors[0].contains("No space left") && errors[0].contains("small"), "{e}");
    assert_eq!(left, Vec::<String>::new(), "scratch left on the full disk");
    assert!(!out.exists());
    assert_eq!(entries(&dir), vec!["small".to_string()]);
    assert!(umount.is_ok_and(|s| s.success()));
    std::fs::remove_dir_all(&dir).ok();
}
