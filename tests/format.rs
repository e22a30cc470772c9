//! The `.mlbvh` file: round trip, byte-identical rebuilds, corruption
//! found and named, atomic writes, quality against obvhs.

mod common;

use mlbvh::builder::file::{BuildOptions, build_file};
use mlbvh::format::MlbvhFile;
use mlbvh::scene::synthetic::Soup;
use mlbvh::{Device, NoProgress};
use mlbvh::{Error, Scene};
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mlbvh-format-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn small_build(name: &str) -> (PathBuf, Vec<u8>) {
    let soup = Soup::new(60_000, 4);
    let options = BuildOptions::default();
    let out = tmp(name);
    let r = build_file(&Device::cpu(4 << 20), &soup, &options, &out, &NoProgress).unwrap();
    assert!(r.blocks >= 4, "want several blocks, got {}", r.blocks);
    let bytes = std::fs::read(&out).unwrap();
    (out, bytes)
}

#[test]
fn round_trip_and_byte_identical_rebuild() {
    let (a, bytes_a) = small_build("a.mlbvh");
    let (_, bytes_b) = small_build("b.mlbvh");
    assert!(bytes_a == bytes_b, "two builds differ");
    let f = MlbvhFile::open(&a).unwrap();
    f.verify().unwrap();
    let h = f.header();
    assert_eq!(h.triangles, 60_000);
    let mut ids = Vec::new();
    for i in 0..h.blocks {
        let b = f.read_block(i).unwrap();
        mlbvh::bvh::validate(&b.nodes, &b.tris, None).unwrap();
        ids.extend(b.tris.iter().map(|t| t.id));
    }
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids, (0..60_000).collect::<Vec<u32>>(), "every kept triangle is referenced");
    assert!(matches!(f.read_block(h.blocks), Err(Error::CorruptBlock { .. })));
}

#[test]
fn truncation_anywhere_is_detected_and_names_the_cut_block() {
    let (src, bytes) = small_build("t.mlbvh");
    let whole = MlbvhFile::open(&src).unwrap();
    let entries = whole.blocks().to_vec();
    let table_end = whole.header().table_offset + 64 * entries.len() as u64;
    let cut = tmp("cut.mlbvh");
    let step = (bytes.len() / 97).max(1);
    for len in (0..bytes.len()).step_by(step).chain([bytes.len() - 1]) {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        let r = MlbvhFile::open(&cut).and_then(|f| f.verify());
        match entries.iter().position(|e| e.offset + e.length > len as u64) {
            // Cut inside a block: that block is named, and refused.
            Some(b) if len as u64 >= table_end => {
                match &r {
                    Err(Error::CorruptBlock { block, .. }) => assert_eq!(*block as usize, b, "cut at {len}"),
                    other => panic!("cut at {len}: {other:?}"),
                }
                let f = MlbvhFile::open(&cut).unwrap();
                assert!(matches!(f.read_block(b as u32), Err(Error::CorruptBlock { .. })));
            }
            // Cut in the header or table, or in the last block's padding.
            _ => assert!(r.is_err(), "truncated to {len} bytes but accepted"),
        }
    }
    std::fs::remove_file(src).ok();
}

#[test]
fn a_flipped_byte_in_a_block_names_that_block() {
    let (_, bytes) = small_build("f.mlbvh");
    let f = MlbvhFile::open(tmp("f.mlbvh")).unwrap();
    let entries = f.blocks().to_vec();
    let bad = tmp("flip.mlbvh");
    for (i, e) in entries.iter().enumerate() {
        for at in [e.offset, e.offset + e.length / 2, e.offset + e.length - 1] {
            let mut b = bytes.clone();
            b[at as usize] ^= 0x40;
            std::fs::write(&bad, &b).unwrap();
            let f = MlbvhFile::open(&bad).unwrap();
            match f.verify() {
                Err(Error::CorruptBlock { block, .. }) => assert_eq!(block as usize, i),
                other => panic!("byte {at} of block {i}: {other:?}"),
            }
            assert!(matches!(f.read_block(i as u32), Err(Error::CorruptBlock { .. })));
        }
    }
    // The header, top tree and table are checked on open.
    let h = f.header();
    for at in [3u64, 100, 250, h.top_offset, h.table_offset + 5] {
        let mut b = bytes.clone();
        b[at as usize] ^= 1;
        std::fs::write(&bad, &b).unwrap();
        assert!(matches!(MlbvhFile::open(&bad), Err(Error::Format { .. })), "byte {at}");
    }
}

#[test]
fn bad_output_and_empty_scene_leave_no_file() {
    let soup = Soup::new(100, 1);
    let r = build_file(
        &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES),
        &soup,
        &BuildOptions::default(),
        std::path::Path::new("/nonexistent-dir/x.mlbvh"),
        &NoProgress,
    );
    assert!(matches!(r, Err(Error::Io { .. })), "{r:?}");
    let empty = Soup::new(0, 1);
    // Its own folder: other tests write beside `tmp()` at the same time.
    let dir = std::env::temp_dir().join(format!("mlbvh-format-empty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("empty.mlbvh");
    assert!(
        build_file(
            &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES),
            &empty,
            &BuildOptions::default(),
            &out,
            &NoProgress
        )
        .is_err()
    );
    assert!(!out.exists());
    assert!(
        std::fs::read_dir(&dir).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains("tmp-")),
        "temporary file left behind"
    );
}

/// The MLBVH, read as one tree, against obvhs `medium_build()` over the
/// whole scene; the bundled dragon cut into blocks at 4 MiB.
#[test]
fn mlbvh_sah_beats_obvhs_medium_on_the_dragon() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let options = BuildOptions::default();
    let out = tmp("dragon.mlbvh");
    let r = build_file(&Device::cpu(4 << 20), &scene, &options, &out, &NoProgress).unwrap();
    assert!(r.blocks >= 8, "{} blocks", r.blocks);
    let (tris, _) = common::obvhs::triangles(&scene);
    let theirs = common::obvhs::sah(&common::obvhs::medium_bvh2(&tris));
    assert!(r.sah <= theirs, "MLBVH SAH {} vs obvhs medium {theirs}", r.sah);
    std::fs::remove_file(out).ok();
}

/// The whole build on the GPU: valid, byte-identical run to run, SAH within
/// 1% of the CPU backend's (float rounding such as FMA contraction may tip
/// a split decision; at 16 MiB the two files are identical), and never past
/// the GPU budget, from 16 MiB to 512 MiB.
#[test]
fn gpu_build_writes_the_cpu_file_within_budget() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    for budget in [16u64 << 20, 64 << 20, 512 << 20] {
        let Some(ctx) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: budget, ..Default::default() })
        else {
            return;
        };
        let gpu = Device::Gpu(Box::new(ctx));
        let options = BuildOptions::default();
        let (a, b) = (tmp(&format!("gpu-{budget}.mlbvh")), tmp(&format!("cpu-{budget}.mlbvh")));
        let rg = build_file(&gpu, &scene, &options, &a, &NoProgress).unwrap();
        let first = std::fs::read(&a).unwrap();
        build_file(&gpu, &scene, &options, &a, &NoProgress).unwrap();
        assert!(std::fs::read(&a).unwrap() == first, "two GPU builds differ at {budget}");
        let rc = build_file(&Device::cpu(budget), &scene, &options, &b, &NoProgress).unwrap();
        assert!(rg.peak_gpu_bytes <= budget, "peak {} over budget {budget}", rg.peak_gpu_bytes);
        assert!(rg.peak_gpu_bytes > 0);
        assert_eq!(rg.blocks, rc.blocks);
        assert!((rg.sah - rc.sah).abs() <= 0.01 * rc.sah, "SAH GPU {} vs CPU {} at {budget}", rg.sah, rc.sah);
        if budget == 16 << 20 {
            assert!(first == std::fs::read(&b).unwrap(), "GPU and CPU files differ at 16 MiB");
        }
        let f = MlbvhFile::open(&a).unwrap();
        f.verify().unwrap();
        let mut ids = Vec::new();
        for i in 0..f.header().blocks {
            ids.extend(f.read_block(i).unwrap().tris.iter().map(|t| t.id));
        }
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), 202_520, "every triangle referenced");
        std::fs::remove_file(a).ok();
        std::fs::remove_file(b).ok();
    }
}

/// Where the GPU budget holds two blocks' working sets, two blocks build
/// at once (one's upload and read-back beside the other's passes), and
/// the trees are those of one block at a time.
#[test]
fn gpu_builds_two_blocks_at_once_where_the_budget_holds_two() {
    let scene = Scene::load(common::data("good/dragon_vrip_res2.ply.gz")).unwrap();
    let mut options = BuildOptions::default();
    // Blocks of at most 30,000 triangles: working sets of 17.8 MB at a
    // 32 MiB budget (one at a time), 19.9 MB at 64 MiB (two); the same
    // blocks at both.
    options.blocks.working_set.max_triangles = 30_000;
    let mut files = Vec::new();
    for (budget, workers) in [(32u64 << 20, 1), (64 << 20, 2)] {
        let Some(ctx) = common::gpu_with(mlbvh::GpuOptions { budget_bytes: budget, ..Default::default() })
        else {
            return;
        };
        let out = tmp(&format!("two-workers-{budget}.mlbvh"));
        let r = build_file(&Device::Gpu(Box::new(ctx)), &scene, &options, &out, &NoProgress).unwrap();
        assert_eq!(r.workers, workers, "at {budget}");
        assert!(r.peak_gpu_bytes <= budget, "peak {} over budget {budget}", r.peak_gpu_bytes);
        let f = MlbvhFile::open(&out).unwrap();
        f.verify().unwrap();
        files.push(f);
        std::fs::remove_file(out).ok();
    }
    let (one, two) = (&files[0], &files[1]);
    assert!(one.blocks().len() > 4, "{} blocks", one.blocks().len());
    assert_eq!(one.blocks(), two.blocks(), "block tables (offsets, checksums) differ");
    assert_eq!(one.top(), two.top());
}

#[path = "common/parts.rs"]
mod parts;
use mlbvh::bvh::{BlockTriangle, Node};
use parts::Parts;

/// Writes `bytes` to a file of its own and opens it.
fn open_bytes(name: &str, bytes: &[u8]) -> Result<MlbvhFile, Error> {
    let p = tmp(name);
    std::fs::write(&p, bytes).unwrap();
    MlbvhFile::open(&p)
}

type BlockEdit = fn(&mut Vec<Node>, &mut Vec<BlockTriangle>, u64);

/// Inner nodes below the root's children, so that a bad link there is not
/// the first thing a traversal meets.
fn deep_inner(n: &[Node]) -> usize {
    (3..n.len()).find(|&i| !n[i].is_leaf()).unwrap()
}

/// Block bytes changed with their checksum recomputed: every tree the
/// tracer could not walk safely is refused by `read_block`, the one path
/// both tracers read blocks through, and the CPU tracer then fails naming
/// the block instead of indexing out of bounds or looping.
#[test]
fn read_block_refuses_trees_a_tracer_cannot_walk() {
    let (_, bytes) = small_build("tree.mlbvh");
    let cases: &[(&str, BlockEdit)] = &[
        ("child past the end", |n, _, _| {
            let i = deep_inner(n);
            n[i].first = n.len() as u32 - 1;
        }),
        ("child index u32::MAX", |n, _, _| {
            let i = deep_inner(n);
            n[i].first = u32::MAX;
        }),
        ("child is the root", |n, _, _| {
            let i = deep_inner(n);
            n[i].first = 0;
        }),
        ("cycle through its own index", |n, _, _| {
            let i = deep_inner(n);
            n[i].first = i as u32;
        }),
        ("cycle to an ancestor", |n, _, _| {
            let i = deep_inner(n);
            n[i].first = n[0].first;
        }),
        ("unreachable subtree", |n, _, _| {
            let i = deep_inner(n);
            n[i].count = 1;
            n[i].first = 0;
        }),
        ("leaf past the triangles", |n, t, _| {
            let i = (0..n.len()).rev().find(|&i| n[i].is_leaf()).unwrap();
            n[i].first = t.len() as u32 - 1;
            n[i].count = 3;
        }),
        ("leaf range overflowing u32", |n, _, _| {
            let i = (0..n.len()).find(|&i| n[i].is_leaf()).unwrap();
            n[i].first = u32::MAX - 1;
            n[i].count = 4;
        }),
        ("triangle id u32::MAX", |_, t, _| t[7].id = u32::MAX),
        ("triangle id = input_triangles", |_, t, input| t[7].id = input as u32),
        ("NaN node box", |n, _, _| n[1].min[1] = f32::NAN),
        ("infinite node box", |n, _, _| n[2].max[0] = f32::INFINITY),
        ("node box min > max", |n, _, _| {
            let i = deep_inner(n);
            n[i].min[2] = n[i].max[2] + 1.0;
        }),
        ("root box NaN", |n, _, _| n[0].max[2] = f32::NAN),
    ];
    let mut accepted = Vec::new();
    let mut run = |name: &str, bad: Vec<u8>| {
        let f = open_bytes("tree-bad.mlbvh", &bad).unwrap();
        match f.read_block(1) {
            Err(Error::CorruptBlock { block: 1, what, .. }) => {
                assert!(!what.contains('\n'), "{name}: {what}")
            }
            Err(e) => panic!("{name}: {e}"),
            Ok(_) => return accepted.push(name.to_string()),
        }
        // Rays at block 1's box: the tracer needs that block and refuses it.
        let e = f.blocks()[1];
        let (lo, hi) = (glam::Vec3::from_array(e.min), glam::Vec3::from_array(e.max));
        let rays = common::camera_rays(16, 16, lo, hi);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            mlbvh::trace::Tracer::new(&f, &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), Default::default())
                .unwrap()
                .trace(&rays, mlbvh::trace::Query::Closest)
                .map(|_| ())
        }));
        assert!(
            matches!(r, Ok(Err(Error::CorruptBlock { block: 1, .. }))),
            "{name}: the CPU tracer gave {r:?}"
        );
    };
    for (name, edit) in cases {
        let mut p = Parts::of(&bytes);
        let input = p.header.input_triangles;
        p.edit_block(1, |n, t| edit(n, t, input));
        run(name, p.bytes());
    }
    // The table entry disagreeing with the block: depth, and the split
    // between nodes and triangles (same section length).
    let mut p = Parts::of(&bytes);
    p.table[1].depth += 1;
    run("table depth one too deep", p.bytes());
    let mut p = Parts::of(&bytes);
    p.table[1].depth -= 1;
    run("table depth one too shallow", p.bytes());
    let mut p = Parts::of(&bytes);
    p.table[1].nodes += 3;
    p.table[1].references -= 2;
    run("table nodes +3, references -2", p.bytes());
    assert!(accepted.is_empty(), "read_block accepted: {accepted:?}");
}

type FileEdit = fn(&mut Parts);

/// A triangle slot whose id no other slot of the block shares.
fn unique_slot(t: &[BlockTriangle]) -> usize {
    (0..t.len()).find(|&k| t.iter().filter(|x| x.id == t[k].id).count() == 1).unwrap()
}

/// Fields changed with every checksum recomputed: `verify` checks each
/// field against the others and names the one that disagrees.
#[test]
fn verify_checks_every_field_against_the_others() {
    // The dragon, for spatial splits (the soup has none), in two blocks.
    let scene = Scene::load(common::data("good/dragon_vrip_res4.ply.gz")).unwrap();
    let options = BuildOptions::default();
    let out = tmp("fields.mlbvh");
    let r = build_file(&Device::cpu(4 << 20), &scene, &options, &out, &NoProgress).unwrap();
    assert!(r.blocks >= 2, "{} blocks", r.blocks);
    let bytes = std::fs::read(&out).unwrap();
    MlbvhFile::open(&out).unwrap().verify().unwrap();
    let cases: &[(&str, &str, FileEdit)] = &[
        ("more triangles than input", "triangles", |p| p.header.triangles = p.header.input_triangles + 1),
        ("triangles off the table's sum", "triangles", |p| p.header.triangles -= 1),
        ("fewer references than triangles", "references", |p| p.header.references = p.header.triangles - 1),
        ("references off the table's sum", "references", |p| p.header.references += 1),
        ("input_triangles 0", "input_triangles", |p| p.header.input_triangles = 0),
        ("input_triangles past 2^32", "input_triangles", |p| p.header.input_triangles = 1 << 40),
        ("leaf_size 0", "leaf_size", |p| p.header.leaf_size = 0),
        ("leaf_size 300", "leaf_size", |p| p.header.leaf_size = 300),
        ("leaf_size below a leaf", "leaf_size", |p| p.header.leaf_size = 1),
        ("split_budget NaN", "split_budget", |p| p.header.split_budget = f32::NAN),
        ("split_budget 0.5", "split_budget", |p| p.header.split_budget = 0.5),
        ("split_budget 1e9", "split_budget", |p| p.header.split_budget = 1e9),
        ("gpu_budget 0", "gpu_budget", |p| p.header.gpu_budget = 0),
        ("scene_min NaN", "scene", |p| p.header.scene_min[0] = f32::NAN),
        ("scene_max infinite", "scene", |p| p.header.scene_max[1] = f32::INFINITY),
        ("scene box inverted", "scene", |p| std::mem::swap(&mut p.header.scene_min, &mut p.header.scene_max)),
        ("scene box grown", "scene", |p| p.header.scene_max[2] += 1.0),
        ("sah NaN", "sah", |p| p.header.sah = f64::NAN),
        ("sah 0", "sah", |p| p.header.sah = 0.0),
        ("sah infinite", "sah", |p| p.header.sah = f64::INFINITY),
        ("sah 1% off", "sah", |p| p.header.sah *= 1.01),
        ("unknown flag", "flags", |p| p.header.flags |= 0x100),
        ("spatial-split flag wrong", "flags", |p| p.header.flags ^= mlbvh::format::FLAG_SPATIAL_SPLITS),
        ("reserved byte", "reserved", |p| p.header.reserved[17] = 1),
        ("entry triangles", "triangles", |p| {
            p.table[1].triangles += 1;
            p.header.triangles += 1;
            p.header.input_triangles += 1;
        }),
        ("split_budget below the references", "split_budget", |p| p.header.split_budget = 1.0),
        ("entry box", "box", |p| p.table[1].min[0] -= 0.5),
        ("top inner box shrunk", "top-level", |p| {
            let i = p.top.iter().position(|n| !n.is_leaf()).unwrap();
            let c = p.top[i].first as usize;
            p.top[c].max[0] = p.top[i].max[0] + 1.0;
        }),
        ("top leaf box", "top-level", |p| {
            let i = p.top.iter().position(|n| n.is_leaf()).unwrap();
            p.top[i].min[1] -= 0.25;
        }),
        ("top node NaN", "top-level", |p| p.top[0].min[0] = f32::NAN),
        ("triangle id past input", "id", |p| {
            let input = p.header.input_triangles as u32;
            p.edit_block(1, |_, t| t[3].id = input);
        }),
        ("triangle id in two blocks", "two blocks", |p| {
            let other = p.block(0).1[0].id;
            p.edit_block(1, |_, t| {
                let k = unique_slot(t);
                t[k].id = other;
            });
        }),
        ("triangle id twice in a block, entry count stale", "triangles", |p| {
            p.edit_block(1, |_, t| {
                let k = unique_slot(t);
                t[k].id = t[(k + 40) % t.len()].id;
            })
        }),
        ("NaN vertex", "vertex", |p| p.edit_block(1, |_, t| t[5].v1[2] = f32::NAN)),
        ("infinite vertex", "vertex", |p| p.edit_block(1, |_, t| t[5].v2[0] = f32::NEG_INFINITY)),
        ("triangle padding", "padding", |p| p.edit_block(1, |_, t| t[5]._pad2 = 9)),
        ("section padding", "padding", |p| {
            let e = *p.table.iter().find(|e| e.length % 4096 != 0).unwrap();
            p.bytes[(e.offset + e.length) as usize] = 1;
        }),
        ("leaf outside its parent", "inside", |p| {
            p.edit_block(1, |n, _| {
                let i = (1..n.len()).find(|&i| n[i].is_leaf()).unwrap();
                n[i].max[0] += 1.0;
            })
        }),
    ];
    let p = Parts::of(&bytes);
    assert!(p.header.references > p.header.triangles, "the cases want spatial splits");
    let mut accepted = Vec::new();
    for (name, word, edit) in cases {
        let mut p = Parts::of(&bytes);
        edit(&mut p);
        // Refused on open or by verify, naming the field.
        match open_bytes("fields-bad.mlbvh", &p.bytes()).and_then(|f| f.verify()) {
            Ok(()) => accepted.push(format!("{name}: sound")),
            Err(e) => {
                let msg = e.to_string();
                if msg.contains('\n') || !msg.contains(word) {
                    accepted.push(format!("{name}: the message does not name {word:?}: {msg}"));
                }
            }
        }
    }
    assert!(accepted.is_empty(), "verify missed these:\n{}", accepted.join("\n"));
}

/// Headers and tables that would overflow u64 arithmetic or ask for huge
/// allocations, and paths that are not files: an error, never a panic, a
/// hang or an allocation the file's length does not back.
#[test]
fn open_refuses_hostile_layouts_and_non_files() {
    let (_, bytes) = small_build("hostile.mlbvh");
    let cases: &[(&str, FileEdit)] = &[
        ("no blocks", |p| {
            p.header.blocks = 0;
            p.header.top_nodes = 0;
            p.header.table_offset = 256;
            p.top.clear();
            p.table.clear();
        }),
        ("2^32 - 1 blocks in a small file", |p| {
            p.header.blocks = u32::MAX;
            p.header.top_nodes = u32::MAX;
            p.header.table_offset = 256 + 32 * u32::MAX as u64;
        }),
        // offset + length wraps to just past 0: a check on the wrapped end
        // passes, and the read would allocate the 2^37-byte length.
        ("section end wrapping past u64", |p| {
            p.header.file_len = u64::MAX;
            let e = &mut p.table[1];
            e.references = u32::MAX;
            e.length = e.nodes as u64 * 32 + e.references as u64 * 48;
            e.offset = (u64::MAX - e.length + 1).next_multiple_of(4096);
        }),
        ("file_len before the first block", |p| p.header.file_len = 300),
        ("file_len u64::MAX, section past the file", |p| {
            p.header.file_len = u64::MAX;
            let e = &mut p.table[0];
            e.references = u32::MAX;
            e.length = e.nodes as u64 * 32 + e.references as u64 * 48;
        }),
        ("entry depth u32::MAX", |p| p.table[0].depth = u32::MAX),
        ("entry with no nodes", |p| {
            let e = &mut p.table[0];
            e.nodes = 0;
            e.references = (e.length / 48) as u32;
            e.length = e.references as u64 * 48;
        }),
    ];
    for (name, edit) in cases {
        let mut p = Parts::of(&bytes);
        edit(&mut p);
        let r = std::panic::catch_unwind(|| {
            let f = open_bytes("hostile-bad.mlbvh", &p.bytes())?;
            for i in 0..f.blocks().len().min(4) as u32 {
                f.read_block(i)?;
            }
            f.verify()
        });
        match r {
            Ok(Err(e)) => assert!(!e.to_string().contains('\n'), "{name}: {e}"),
            Ok(Ok(())) => panic!("{name}: accepted"),
            Err(_) => panic!("{name}: panicked"),
        }
    }
    // The scene box, which tools aim rays and cameras at without reading
    // a block, is refused on open when it is not the top root's box.
    let scene: &[(&str, FileEdit)] = &[
        ("scene box NaN", |p| p.header.scene_min[1] = f32::NAN),
        ("scene box huge", |p| p.header.scene_max = [3e38; 3]),
        ("scene box inverted", |p| std::mem::swap(&mut p.header.scene_min, &mut p.header.scene_max)),
    ];
    for (name, edit) in scene {
        let mut p = Parts::of(&bytes);
        edit(&mut p);
        match open_bytes("hostile-bad.mlbvh", &p.bytes()) {
            Err(Error::Format { what, .. }) => assert!(what.contains("scene box"), "{name}: {what}"),
            other => panic!("{name}: open gave {other:?}"),
        }
    }
    // Not regular files: a directory, a device, a FIFO (whose open would
    // block until a writer came).
    let fifo = tmp("fifo.mlbvh");
    std::fs::remove_file(&fifo).ok();
    let made = std::process::Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success());
    let mut paths = vec![std::env::temp_dir(), PathBuf::from("/dev/zero")];
    if made {
        paths.push(fifo.clone());
    }
    for path in paths {
        let (tx, rx) = std::sync::mpsc::channel();
        let p = path.clone();
        std::thread::spawn(move || tx.send(MlbvhFile::open(&p).map(|_| ()).map_err(|e| e.to_string())));
        match rx.recv_timeout(std::time::Duration::from_secs(20)) {
            Ok(Err(e)) => assert!(!e.contains('\n'), "{}: {e}", path.display()),
            Ok(Ok(())) => panic!("{}: opened", path.display()),
            Err(_) => panic!("{}: open hangs", path.display()),
        }
    }
    std::fs::remove_file(&fifo).ok();
}

/// The in-memory reader (for fuzzing without a filesystem) sees what the
/// file reader sees, with the same checks.
#[test]
fn from_bytes_reads_what_open_reads() {
    let (path, bytes) = small_build("mem.mlbvh");
    let f = MlbvhFile::open(&path).unwrap();
    let m = MlbvhFile::from_bytes("mem.mlbvh", bytes.clone()).unwrap();
    assert_eq!((m.header(), m.top(), m.blocks()), (f.header(), f.top(), f.blocks()));
    for i in 0..f.header().blocks {
        assert_eq!(m.read_block(i).unwrap(), f.read_block(i).unwrap());
    }
    m.verify().unwrap();
    let r = MlbvhFile::from_reader("cursor", std::io::Cursor::new(bytes.clone())).unwrap();
    assert_eq!(r.actual_len(), bytes.len() as u64);
    for len in [0, 255, 256, 300, bytes.len() / 2, bytes.len() - 1] {
        let e = MlbvhFile::from_bytes("cut", bytes[..len].to_vec()).and_then(|m| m.verify()).unwrap_err();
        assert!(e.to_string().starts_with("cut: "), "{e}");
    }
}

fn own_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mlbvh-format-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A file of no blocks through the writer; its commit is what is tested.
fn empty_commit(out: &std::path::Path) -> mlbvh::Result<u64> {
    let mut w = mlbvh::format::Writer::create(out)?;
    w.reserve(0)?;
    w.finish(&[], bytemuck::Zeroable::zeroed())
}

/// The writer never renames over a folder, a FIFO or a symbolic link,
/// checked on create and again on commit (the target may change between).
#[cfg(unix)]
#[test]
fn writer_refuses_folders_special_files_and_links() {
    use std::os::unix::fs::FileTypeExt;
    let dir = own_dir("special");
    let fifo = dir.join("fifo.mlbvh");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    std::fs::create_dir(dir.join("folder.mlbvh")).unwrap();
    std::fs::write(dir.join("target"), b"precious").unwrap();
    std::os::unix::fs::symlink(dir.join("target"), dir.join("link.mlbvh")).unwrap();
    for name in ["fifo.mlbvh", "folder.mlbvh", "link.mlbvh", "folder.mlbvh/", "new.mlbvh/"] {
        let p = PathBuf::from(format!("{}/{name}", dir.display()));
        assert!(matches!(mlbvh::format::Writer::create(&p), Err(Error::Output { .. })), "{name}");
        assert!(matches!(empty_commit(&p), Err(Error::Output { .. })), "{name}");
    }
    // Made a FIFO while the file is being written: the commit refuses.
    let late = dir.join("late.mlbvh");
    let mut w = mlbvh::format::Writer::create(&late).unwrap();
    w.reserve(0).unwrap();
    assert!(std::process::Command::new("mkfifo").arg(&late).status().unwrap().success());
    assert!(matches!(w.finish(&[], bytemuck::Zeroable::zeroed()), Err(Error::Output { .. })));
    assert!(std::fs::symlink_metadata(&late).unwrap().file_type().is_fifo());
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    assert!(dir.join("folder.mlbvh").is_dir());
    assert_eq!(std::fs::read(dir.join("link.mlbvh")).unwrap(), b"precious");
    assert!(
        std::fs::read_dir(&dir).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains("tmp-")),
        "temporary left"
    );
    // A regular file is replaced.
    std::fs::write(dir.join("old.mlbvh"), b"old").unwrap();
    empty_commit(&dir.join("old.mlbvh")).unwrap();
    assert!(std::fs::read(dir.join("old.mlbvh")).unwrap().starts_with(b"MLBVH"));
    std::fs::remove_dir_all(&dir).ok();
}

/// Creating a writer removes the temporaries of the same output that a
/// killed writer left (nobody holds their lock): this version's
/// `.NAME.mlbvh-tmp-PID-N`, and an older version's `NAME.tmp-PID[-N]`
/// only when its bytes are a .mlbvh's (the magic, the zeroed header room,
/// or empty) and it is this user's. It keeps those a live writer holds,
/// and every file that is not one, such as a user's `NAME.tmp-2024-06`.
#[test]
fn stale_temporaries_of_the_same_output_are_removed() {
    let dir = own_dir("stale");
    let mut magic = mlbvh::format::MAGIC.to_vec();
    magic.extend_from_slice(&[7u8; 300]);
    let stale: Vec<(PathBuf, Vec<u8>)> = vec![
        (dir.join(".out.mlbvh.mlbvh-tmp-4242-7"), b"anything".to_vec()),
        (dir.join("out.mlbvh.tmp-4242"), magic.clone()),
        (dir.join("out.mlbvh.tmp-4243"), Vec::new()),
        (dir.join("out.mlbvh.tmp-4244-2"), vec![0u8; 5000]),
    ];
    for (s, bytes) in &stale {
        std::fs::write(s, bytes).unwrap();
    }
    let live = [dir.join(".out.mlbvh.mlbvh-tmp-4343-0"), dir.join("out.mlbvh.tmp-4343")];
    let held: Vec<std::fs::File> = live
        .iter()
        .map(|l| {
            std::fs::write(l, &magic).unwrap();
            let f = std::fs::File::open(l).unwrap();
            f.lock().unwrap();
            f
        })
        .collect();
    let keep = [
        dir.join("out.mlbvh.tmp-notes"),
        dir.join("out.mlbvh.tmp-"),
        dir.join("other.mlbvh.tmp-4242"),
        dir.join("out.mlbvh.tmp-12x"),
        dir.join("out.mlbvh.tmp-2024-06"),
        dir.join("out.mlbvh.tmp-99"),
        dir.join(".other.mlbvh.mlbvh-tmp-1-2"),
        dir.join(".out.mlbvh.mlbvh-tmp-1"),
        dir.join(".out.mlbvh.mlbvh-tmp-1-x"),
    ];
    for k in &keep {
        std::fs::write(k, b"keep").unwrap();
    }
    // Of another user: kept, whatever it holds (needs root to make).
    #[cfg(unix)]
    let theirs = {
        let p = dir.join("out.mlbvh.tmp-4545");
        std::fs::write(&p, &magic).unwrap();
        std::os::unix::fs::chown(&p, Some(54321), None).is_ok().then_some(p)
    };
    let out = dir.join("out.mlbvh");
    // The create says what it removed (a Writer's create is this one).
    let f = mlbvh::format::AtomicFile::create(&out).unwrap();
    let mut removed = f.removed_stale().to_vec();
    removed.sort();
    let mut want: Vec<PathBuf> = stale.iter().map(|(s, _)| s.clone()).collect();
    want.sort();
    assert_eq!(removed, want);
    drop(f);
    assert_eq!(mlbvh::format::remove_stale_temporaries(&out), Vec::<PathBuf>::new());
    build_file(
        &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES),
        &Soup::new(2000, 1),
        &BuildOptions::default(),
        &out,
        &NoProgress,
    )
    .unwrap();
    for (s, _) in &stale {
        assert!(!s.exists(), "{} left", s.display());
    }
    for l in &live {
        assert!(l.exists(), "a live writer's temporary {} was removed", l.display());
    }
    for k in &keep {
        assert_eq!(std::fs::read(k).unwrap(), b"keep", "{}", k.display());
    }
    #[cfg(unix)]
    if let Some(p) = &theirs {
        assert!(p.exists(), "another user's file was removed");
    }
    drop(held);
    MlbvhFile::open(&out).unwrap().verify().unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

/// A rewrite keeps the old file's permissions (a 0600 file stays 0600), a
/// new output gets what a plain create gives (0666 less the umask), and
/// the temporary is 0600 while it is written.
#[cfg(unix)]
#[test]
fn outputs_keep_the_old_files_permissions() {
    use std::io::Write;
    use std::os::unix::fs::PermissionsExt;
    let dir = own_dir("perms");
    let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o7777;
    let private = dir.join("private.bin");
    std::fs::write(&private, b"old").unwrap();
    std::fs::set_permissions(&private, std::fs::Permissions::from_mode(0o600)).unwrap();
    let mut f = mlbvh::format::AtomicFile::create(&private).unwrap();
    assert_eq!(mode(f.temp_path()) & 0o077, 0, "the temporary is readable by others");
    f.write_all(b"new").unwrap();
    f.commit().unwrap();
    assert_eq!(std::fs::read(&private).unwrap(), b"new");
    assert_eq!(mode(&private), 0o600);
    let wide = dir.join("wide.bin");
    std::fs::write(&wide, b"old").unwrap();
    std::fs::set_permissions(&wide, std::fs::Permissions::from_mode(0o664)).unwrap();
    empty_commit(&wide).unwrap();
    assert_eq!(mode(&wide), 0o664);
    // A new output: as a plain create in the same folder would make it.
    let plain = dir.join("plain.bin");
    std::fs::File::create(&plain).unwrap();
    let fresh = dir.join("fresh.mlbvh");
    empty_commit(&fresh).unwrap();
    assert_eq!(mode(&fresh), mode(&plain));
    std::fs::remove_dir_all(&dir).ok();
}

/// `bytes` with its header's version set to `version` and the header
/// checksum redone.
fn with_version(bytes: &[u8], version: u32) -> Vec<u8> {
    let mut h: mlbvh::format::Header = bytemuck::pod_read_unaligned(&bytes[..256]);
    h.version = version;
    h.checksum = h.compute_checksum();
    let mut out = bytes.to_vec();
    out[..256].copy_from_slice(bytemuck::bytes_of(&h));
    out
}

/// Version 1 files still open and verify, each by its own references
/// bound: a block of a fan (46 triangles sharing a vertex, split into
/// more than 1.3 × 46 references under version 2's floor of 256
/// duplicates) verifies as version 2 and fails as version 1; the same
/// scene's tree without spatial splits verifies as either.
#[test]
fn version_1_files_read_and_verify_by_their_own_bound() {
    let mut b = mlbvh::SceneBuilder::new();
    let rim = |k: usize| {
        let a = k as f32 / 48.0 * std::f32::consts::TAU;
        glam::Vec3::new(50.0 * a.cos(), -0.3, 50.0 * a.sin())
    };
    for k in 1..47 {
        b.push(rim(0), rim(k), rim(k + 1)).unwrap();
    }
    let scene = b.finish().unwrap();
    let out = tmp("fan-v2.mlbvh");
    let r = build_file(&Device::cpu(4 << 20), &scene, &BuildOptions::default(), &out, &NoProgress).unwrap();
    assert!(r.references as f64 > 1.3 * 46.0, "{} references", r.references);
    let v2 = std::fs::read(&out).unwrap();
    let f = open_bytes("fan-as-v2.mlbvh", &v2).unwrap();
    assert_eq!(f.header().version, mlbvh::format::VERSION);
    f.verify().unwrap();
    let v1 = open_bytes("fan-as-v1.mlbvh", &with_version(&v2, 1)).unwrap();
    let e = v1.verify().unwrap_err().to_string();
    assert!(e.contains("more than split_budget"), "{e}");
    let mut options = BuildOptions::default();
    options.sbvh.split_budget = 1.0;
    build_file(&Device::cpu(4 << 20), &scene, &options, &out, &NoProgress).unwrap();
    let plain = std::fs::read(&out).unwrap();
    open_bytes("plain-as-v1.mlbvh", &with_version(&plain, 1)).unwrap().verify().unwrap();
    for bad in [0, 3] {
        let e = open_bytes("bad-version.mlbvh", &with_version(&plain, bad)).unwrap_err().to_string();
        assert!(e.contains("not supported"), "{e}");
    }
    std::fs::remove_file(out).ok();
}
