//! `render`: a picture through the tracer. Primary rays from the
//! library's pinhole camera, normals from neighbouring hit points, then
//! normal, depth or ambient-occlusion shading (AO by any-hit rays).

use crate::files::{notice_removed, refuse_input};
use crate::progress::{Bar, Overall};
use crate::report;
use crate::scene::{Cap, parse_max_triangles};
use crate::sizes::{parse_budget, parse_size};
use glam::Vec3;
use mlbvh::Backend;
use mlbvh::trace::{CameraBasis, Hit, Query, Ray, Tracer};
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Most pixels a render may have: it holds about 80 bytes a pixel.
const MAX_PIXELS: u64 = 1 << 24;
/// Rays traced at once (primary and AO), for bounded memory.
const RENDER_BATCH: usize = 1 << 20;
/// Most `--ao-samples`: at 4096 a pixel's AO estimate has a standard
/// error of at most 0.5/sqrt(4096) = 0.008 (two 8-bit steps at worst),
/// past which more samples are only time; and a picture of the most
/// pixels (2^24) at 4096 is already 2^36 rays.
const MAX_AO_SAMPLES: u32 = 4096;

#[derive(clap::Args)]
pub struct RenderArgs {
    /// A .mlbvh file, or a scene to build first (a file, or generated:
    /// synthetic:N[:SEED], architecture:N[:SEED], copies:K[:SEED]:PATH).
    input: PathBuf,
    /// Output image: .png (8-bit sRGB) or .exr (linear depth or AO).
    #[arg(short, long)]
    output: PathBuf,
    /// Where to build a scene input (replaced if it exists).
    #[arg(long)]
    mlbvh: Option<PathBuf>,
    #[arg(long, default_value_t = 640)]
    width: u32,
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// "auto" frames the scene box; or eye=x,y,z,at=x,y,z,fov=deg.
    #[arg(long, default_value = "auto")]
    camera: String,
    #[arg(long, default_value = "ao")]
    shade: Shade,
    /// Any-hit rays a shaded pixel, 1..=4096 (past 4096 more samples
    /// change a pixel by under two 8-bit steps; they are only time).
    #[arg(
        long,
        default_value_t = 8,
        value_parser = clap::value_parser!(u32).range(1..=MAX_AO_SAMPLES as i64)
    )]
    ao_samples: u32,
    #[arg(long, default_value = "256MiB", value_parser = parse_budget)]
    gpu_budget: u64,
    #[arg(long, default_value = "1GiB", value_parser = parse_size)]
    ram_budget: u64,
    #[arg(long, default_value = "auto")]
    backend: Backend,
    /// Most input triangles a scene input may have (default: what
    /// physical memory holds through a build, at 128 bytes a triangle).
    #[arg(long, value_parser = parse_max_triangles)]
    max_triangles: Option<u64>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, clap::ValueEnum)]
enum Shade {
    Normal,
    Depth,
    Ao,
}

struct Camera {
    eye: Vec3,
    at: Vec3,
    fov: f32,
}

/// `--camera` for the scene box `[lo, hi]`.
fn parse_camera(s: &str, lo: Vec3, hi: Vec3) -> mlbvh::Result<Camera> {
    let c = (lo + hi) * 0.5;
    let r = ((hi - lo).length() * 0.5).max(1e-6);
    if s == "auto" {
        return Ok(Camera { eye: mlbvh::trace::framing_eye(lo, hi), at: c, fov: 45.0 });
    }
    let bad = || mlbvh::Error::InvalidOption {
        name: "camera",
        what: format!("{s:?} is not auto or eye=x,y,z,at=x,y,z,fov=deg"),
    };
    let mut cam = Camera { eye: c + Vec3::Z * r * 2.4, at: c, fov: 45.0 };
    let mut rest = s;
    while !rest.is_empty() {
        let (key, tail) = rest.split_once('=').ok_or_else(bad)?;
        let n = if key == "fov" { 1 } else { 3 };
        let parts: Vec<&str> = tail.splitn(n + 1, ',').collect();
        if parts.len() < n {
            return Err(bad());
        }
        let nums: Vec<f32> = parts[..n]
            .iter()
            .map(|p| p.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad())?;
        match key.trim() {
            "eye" => cam.eye = Vec3::from_slice(&nums),
            "at" => cam.at = Vec3::from_slice(&nums),
            "fov" => cam.fov = nums[0],
            _ => return Err(bad()),
        }
        rest = parts.get(n).copied().unwrap_or("");
    }
    // A field of view in (0, 180) (NaN is not), and a view direction
    // that normalises: not NaN, not too short to.
    let fw = (cam.at - cam.eye).normalize_or_zero();
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    let bad_fov = !(cam.fov > 0.0 && cam.fov < 180.0);
    if bad_fov || !cam.eye.is_finite() || !cam.at.is_finite() || fw == Vec3::ZERO {
        return Err(bad());
    }
    Ok(cam)
}

/// The image format, from the output's extension.
#[derive(Clone, Copy, PartialEq)]
enum Format {
    Png,
    Exr,
}

/// The options that need no file: image format, size and camera syntax.
fn check_options(a: &RenderArgs) -> mlbvh::Result<Format> {
    let ext = a.output.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let format = match ext.as_str() {
        "png" => Format::Png,
        "exr" => Format::Exr,
        _ => {
            return Err(mlbvh::Error::InvalidOption {
                name: "output",
                what: format!("{} is not a .png or .exr path", a.output.display()),
            });
        }
    };
    let (width, height) = (a.width, a.height);
    if width == 0 || height == 0 {
        return Err(mlbvh::Error::InvalidOption {
            name: "width/height",
            what: format!("{width}x{height}: --width and --height must be at least 1"),
        });
    }
    if width as u64 * height as u64 > MAX_PIXELS {
        return Err(mlbvh::Error::InvalidOption {
            name: "width/height",
            what: format!(
                "{width}x{height} is {} pixels, more than the {MAX_PIXELS} (4096x4096) \
                 a render holds in memory",
                width as u64 * height as u64
            ),
        });
    }
    // The camera's syntax, before any work (the box comes later).
    parse_camera(&a.camera, Vec3::ZERO, Vec3::ONE)?;
    Ok(format)
}

/// Where a scene input is built (`None` for a .mlbvh input): the path
/// the user named, or STEM.mlbvh beside the picture, which must not exist
/// (it is no file the user named to be replaced).
fn build_target(a: &RenderArgs, is_mlbvh: bool, synthetic: bool) -> mlbvh::Result<Option<PathBuf>> {
    match (is_mlbvh, &a.mlbvh) {
        (true, Some(_)) => Err(mlbvh::Error::InvalidOption {
            name: "mlbvh",
            what: "--mlbvh names where to build a scene; the input is a .mlbvh file already".into(),
        }),
        (true, None) => Ok(None),
        (false, Some(p)) => Ok(Some(p.clone())),
        (false, None) => {
            // A generated scene builds into its spec with ':' (and, for
            // copies, the path's separators) as '-': synthetic-N[-SEED].mlbvh.
            let stem = if synthetic {
                a.input
                    .to_string_lossy()
                    .chars()
                    .map(|c| if c.is_alphanumeric() || "._".contains(c) { c } else { '-' })
                    .collect::<String>()
            } else {
                a.input
                    .file_name()
                    .map(|n| n.to_string_lossy().split('.').next().unwrap_or("").to_string())
                    .filter(|s| !s.is_empty())
                    .unwrap_or_else(|| "scene".into())
            };
            let p = a.output.with_file_name(format!("{stem}.mlbvh"));
            if std::fs::symlink_metadata(&p).is_ok() {
                return Err(mlbvh::Error::Output {
                    path: p.clone(),
                    what: format!(
                        "exists and render would build {} into it: render it (mlbvh render {} -o {}), \
                         build elsewhere with --mlbvh PATH, or remove it",
                        a.input.display(),
                        p.display(),
                        a.output.display()
                    ),
                });
            }
            Ok(Some(p))
        }
    }
}

/// Builds the scene input into `out` at the default build options.
fn build_scene(a: &RenderArgs, device: &mlbvh::Device, out: &Path) -> mlbvh::Result<()> {
    // Neither output may be a file the load read.
    let (scene, _) = crate::load_scene(
        &a.input,
        Cap::new(a.max_triangles),
        &[(&a.output, "-o"), (out, "--mlbvh")],
        false,
    )?;
    // The blocks are sized for the device's budget (`--gpu-budget`).
    let options = mlbvh::builder::file::BuildOptions::default();
    let r = crate::build_into(device, &scene, &options, out, &Bar::new(a.json))?;
    eprintln!(
        "built {}: {} triangles in {} blocks, SAH {:.2}, {:.2} s",
        out.display(),
        r.triangles,
        r.blocks,
        r.sah,
        r.seconds.total
    );
    Ok(())
}

/// One tracer for primary and AO rays (blocks stay cached between them),
/// fed in batches of [`RENDER_BATCH`] so its memory follows the batch,
/// not the picture or the samples.
struct Batches<'a> {
    tracer: Tracer<'a>,
    overall: &'a Overall<'a>,
}

impl Batches<'_> {
    fn trace(&mut self, rays: &[Ray], query: Query) -> mlbvh::Result<Vec<Hit>> {
        let mut hits = Vec::with_capacity(rays.len());
        for chunk in rays.chunks(RENDER_BATCH) {
            let (h, _) = self.tracer.trace(chunk, query)?;
            self.overall.advance(chunk.len() as u64);
            hits.extend(h);
        }
        Ok(hits)
    }
}

/// Each pixel's hit point, if its primary ray hit.
fn hit_points(rays: &[Ray], hits: &[Hit]) -> Vec<Option<Vec3>> {
    rays.iter().zip(hits).map(|(r, h)| h.is_hit().then(|| r.origin() + r.dir() * h.t)).collect()
}

/// Normals from each hit point's screen-space neighbours (the hit records
/// carry no normal; this needs no triangle data), facing the ray.
fn normals(rays: &[Ray], p: &[Option<Vec3>], w: usize, h: usize) -> Vec<Option<Vec3>> {
    let normal = |x: usize, y: usize| -> Option<Vec3> {
        let c = p[y * w + x]?;
        let dx = if x + 1 < w { p[y * w + x + 1].map(|q| q - c) } else { None }
            .or_else(|| if x > 0 { p[y * w + x - 1].map(|q| c - q) } else { None })?;
        let dy = if y + 1 < h { p[(y + 1) * w + x].map(|q| q - c) } else { None }
            .or_else(|| if y > 0 { p[(y - 1) * w + x].map(|q| c - q) } else { None })?;
        let n = dy.cross(dx).normalize_or_zero();
        if n == Vec3::ZERO {
            return None;
        }
        Some(if n.dot(rays[y * w + x].dir()) > 0.0 { -n } else { n })
    };
    (0..w * h).map(|i| normal(i % w, i / w)).collect()
}

/// Each pixel's fraction of `samples` cosine-weighted hemisphere rays
/// (any hit, out to 0.3 of the scene's `radius`) that hit nothing; 1
/// where there is no normal. Returns the values and the AO rays traced.
fn ambient_occlusion(
    batches: &mut Batches,
    p: &[Option<Vec3>],
    normals: &[Option<Vec3>],
    samples: u32,
    radius: f32,
) -> mlbvh::Result<(Vec<f32>, u64)> {
    let mut seed = 0x9E37_79B9u32;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        seed as f32 / u32::MAX as f32
    };
    let n = p.len();
    let shaded = (0..n).filter(|&i| normals[i].is_some() && p[i].is_some()).count() as u64;
    batches.overall.restart(shaded * samples as u64);
    let mut open = vec![0u32; n];
    let mut ao_rays = 0u64;
    let mut ao = Vec::with_capacity(RENDER_BATCH.min((shaded * samples as u64) as usize));
    let mut owner: Vec<u32> = Vec::with_capacity(ao.capacity());
    let mut flush = |ao: &mut Vec<Ray>, owner: &mut Vec<u32>| -> mlbvh::Result<()> {
        let occl = batches.trace(ao, Query::Any)?;
        for (k, o) in occl.iter().enumerate() {
            if !o.is_hit() {
                open[owner[k] as usize] += 1;
            }
        }
        ao_rays += ao.len() as u64;
        ao.clear();
        owner.clear();
        Ok(())
    };
    for (i, nrm) in normals.iter().enumerate() {
        let (Some(nrm), Some(pt)) = (*nrm, p[i]) else { continue };
        let t = if nrm.x.abs() < 0.9 { Vec3::X } else { Vec3::Y };
        let b1 = nrm.cross(t).normalize();
        let b2 = nrm.cross(b1);
        for _ in 0..samples {
            let (r1, r2) = (rnd(), rnd());
            let phi = std::f32::consts::TAU * r1;
            let (sr, z) = (r2.sqrt(), (1.0 - r2).max(0.0).sqrt());
            let d = b1 * (sr * phi.cos()) + b2 * (sr * phi.sin()) + nrm * z;
            ao.push(Ray::new(pt + nrm * radius * 1e-4, d, 0.0, radius * 0.3));
            owner.push(i as u32);
            if ao.len() == RENDER_BATCH {
                flush(&mut ao, &mut owner)?;
            }
        }
    }
    if !ao.is_empty() {
        flush(&mut ao, &mut owner)?;
    }
    let value = (0..n)
        .map(|i| if normals[i].is_some() { open[i] as f32 / samples.max(1) as f32 } else { 1.0 })
        .collect();
    Ok((value, ao_rays))
}

/// The picture as computed: per pixel the primary hit, the normal and
/// the shade's value (depth or AO; unused for normals).
struct Picture<'a> {
    w: usize,
    h: usize,
    shade: Shade,
    hits: &'a [Hit],
    normals: &'a [Option<Vec3>],
    value: &'a [f32],
}

impl Picture<'_> {
    /// Linear values: normals as RGB, depth or AO as grey.
    fn write_exr(&self, out: &mut (impl Write + Seek)) -> Result<(), String> {
        use exr::prelude::{Image, SpecificChannels, Vec2, WritableImage};
        let (v, n, c, shade) = (self.value, self.normals, self.w, self.shade);
        let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| -> (f32, f32, f32) {
            match shade {
                Shade::Normal => n[y * c + x].map_or((0.0, 0.0, 0.0), |q| (q.x, q.y, q.z)),
                _ => (v[y * c + x], v[y * c + x], v[y * c + x]),
            }
        });
        Image::from_channels((self.w, self.h), channels).write().to_buffered(out).map_err(|e| e.to_string())
    }

    /// 8-bit sRGB: AO lit by a soft key light from the camera's upper
    /// right (`basis`), depth near-bright, normals mapped to [0, 255].
    fn write_png(&self, basis: CameraBasis, out: &mut (impl Write + Seek)) -> Result<(), String> {
        let value = self.value;
        let finite: Vec<f32> = value.iter().copied().filter(|x| x.is_finite()).collect();
        let (dmin, dmax) = finite.iter().fold((f32::MAX, 0f32), |(a, b), &x| (a.min(x), b.max(x)));
        let mut img = image::RgbImage::new(self.w as u32, self.h as u32);
        let CameraBasis { forward: fw, right, up } = basis;
        let light = (up * 0.8 - fw * 0.6 + right * 0.3).normalize();
        for (i, &v) in value.iter().enumerate() {
            let rgb = match (self.shade, self.normals[i]) {
                (_, None) if !self.hits[i].is_hit() => [30, 34, 40],
                (Shade::Normal, Some(q)) => [q.x, q.y, q.z].map(|c| ((c * 0.5 + 0.5) * 255.0) as u8),
                (Shade::Depth, _) => {
                    let g = 1.0 - (v - dmin) / (dmax - dmin).max(1e-20);
                    [(g * 255.0) as u8; 3]
                }
                (Shade::Ao, n) => {
                    // AO times a soft key light, gamma-encoded.
                    let key = n.map_or(1.0, |q| 0.35 + 0.65 * q.dot(light).max(0.0));
                    let g = (v.clamp(0.0, 1.0) * key).powf(1.0 / 2.2);
                    [(g * 240.0 + 10.0) as u8, (g * 235.0 + 12.0) as u8, (g * 225.0 + 18.0) as u8]
                }
                _ => [128, 128, 128],
            };
            img.put_pixel((i % self.w) as u32, (i / self.w) as u32, image::Rgb(rgb));
        }
        img.write_to(out, image::ImageFormat::Png).map_err(|e| e.to_string())
    }
}

pub fn render(a: RenderArgs) -> mlbvh::Result<report::Render> {
    let format = check_options(&a)?;
    let is_mlbvh = a.input.extension().is_some_and(|e| e == "mlbvh");
    let synthetic = !is_mlbvh && a.input.to_str().is_some_and(crate::scene::is_generated);
    // Before any work, the file the user named; a scene's other files (a
    // glTF's buffers) after its load, before any output is committed.
    let inputs = if synthetic { vec![] } else { vec![a.input.clone()] };
    refuse_input(&a.output, "-o", &inputs)?;
    let build_to = build_target(&a, is_mlbvh, synthetic)?;
    if let Some(p) = &build_to {
        mlbvh::format::check_output(p)?;
        refuse_input(p, "--mlbvh", &inputs)?;
        if mlbvh::format::same_file(p, &a.output) {
            return Err(mlbvh::Error::Output {
                path: p.clone(),
                what: "--mlbvh and -o name the same file; name two".into(),
            });
        }
    }
    // Opened first: an unwritable output fails before any work.
    let image_file = mlbvh::format::AtomicFile::create(&a.output)?;
    notice_removed(image_file.removed_stale());
    let device = crate::open_device(a.backend, a.gpu_budget)?;
    let t0 = Instant::now();
    if let Some(out) = &build_to {
        build_scene(&a, &device, out)?;
    }
    let f = mlbvh::format::MlbvhFile::open(build_to.as_ref().unwrap_or(&a.input))?;
    f.check_complete()?;
    let (lo, hi) = (Vec3::from_array(f.header().scene_min), Vec3::from_array(f.header().scene_max));
    let cam = parse_camera(&a.camera, lo, hi)?;
    let (w, h) = (a.width as usize, a.height as usize);
    let rays = mlbvh::trace::pinhole_rays(w, h, cam.eye, cam.at, cam.fov);
    let bar = Bar::new(a.json);
    let overall = Overall::new(&bar, rays.len() as u64);
    let options = mlbvh::trace::TraceOptions { ram_budget: a.ram_budget, ..Default::default() };
    let tracer = Tracer::new(&f, &device, options)?.with_progress(&overall);
    let mut batches = Batches { tracer, overall: &overall };
    let tt = Instant::now();
    let hits = batches.trace(&rays, Query::Closest)?;
    let p = hit_points(&rays, &hits);
    let normals = normals(&rays, &p, w, h);
    let (value, ao_rays) = match a.shade {
        Shade::Depth => (hits.iter().map(|x| if x.is_hit() { x.t } else { f32::INFINITY }).collect(), 0),
        Shade::Normal => (vec![0f32; w * h], 0),
        Shade::Ao => ambient_occlusion(&mut batches, &p, &normals, a.ao_samples, (hi - lo).length() * 0.5)?,
    };
    let trace_secs = tt.elapsed().as_secs_f64();
    bar.clear();
    let picture = Picture { w, h, shade: a.shade, hits: &hits, normals: &normals, value: &value };
    let encode_err = |what: String| mlbvh::Error::Encode { path: a.output.clone(), what };
    let mut image_file = std::io::BufWriter::with_capacity(1 << 20, image_file);
    match format {
        Format::Exr => picture.write_exr(&mut image_file),
        Format::Png => picture.write_png(CameraBasis::look_at(cam.eye, cam.at), &mut image_file),
    }
    .map_err(encode_err)?;
    image_file
        .into_inner()
        .map_err(|e| mlbvh::Error::Io { path: a.output.clone(), source: e.into_error() })?
        .commit()?;
    Ok(report::Render {
        primary_hits: hits.iter().filter(|x| x.is_hit()).count(),
        output: a.output,
        width: w,
        height: h,
        ao_rays,
        backend: device.name(),
        adapter: device.adapter(),
        seconds: report::RenderSeconds { trace: trace_secs, total: t0.elapsed().as_secs_f64() },
    })
}
