//! Generated scenes for tests and benchmarks, deterministic from a seed.
//!
//! - [`Soup`] is a "triangle soup": small random triangles whose centres
//!   cluster around a few hundred spheres of varied size inside a unit
//!   cube, so its density is uneven like a real scene's. No file, no
//!   allocation beyond one chunk at a time.
//! - [`Copies`] is K copies of a base scene (a scan, say) under random
//!   rigid transforms, partly overlapping, like instanced scans.
//! - [`Architecture`] is a building of floors and rooms: large slab and
//!   roof triangles, long thin wall, column and rail triangles, stairs,
//!   furniture and finely tessellated small objects side by side, the mix
//!   that makes blocks cut from centroid order overlap.
use super::{CHUNK_TRIANGLES, Chunk, Defect, DropStats, MAX_TRIANGLE_IDS, Triangle, TriangleSource};
use crate::error::{Error, Result};
use glam::{DMat3, DQuat, DVec3, Vec3};

/// A deterministic generated scene of `len` triangles (ids `0..len`).
///
/// ```
/// use mlbvh::TriangleSource;
/// let soup = mlbvh::scene::synthetic::Soup::new(1000, 7);
/// assert_eq!(soup.len(), 1000);
/// ```
#[derive(Clone, Debug)]
pub struct Soup {
    len: u64,
    seed: u64,
}

impl Soup {
    pub fn new(len: u64, seed: u64) -> Self {
        Soup { len: len.min(u32::MAX as u64), seed }
    }

    /// The triangle with id `i`.
    pub fn triangle(&self, i: u64) -> Triangle {
        let mut r = Rng(splitmix(self.seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        // A cluster per id bucket: centre and radius from the cluster's own seed.
        let cluster = i % 509;
        let mut cr = Rng(splitmix(self.seed.wrapping_add(cluster * 7919 + 1)));
        let centre = Vec3::new(cr.f(), cr.f(), cr.f());
        let radius = 0.002 + 0.2 * cr.f() * cr.f();
        let dir = Vec3::new(r.f() - 0.5, r.f() - 0.5, r.f() - 0.5).normalize_or(Vec3::X);
        let p = centre + dir * radius * r.f().cbrt();
        let size = radius * 0.01 + 1e-5;
        let e1 = Vec3::new(r.f() - 0.5, r.f() - 0.5, r.f() - 0.5) * size;
        let e2 = Vec3::new(r.f() - 0.5, r.f() - 0.5, r.f() - 0.5) * size;
        let t = Triangle::new(p, p + e1, p + e2);
        if t.defect().is_some() { Triangle::new(p, p + Vec3::X * size, p + Vec3::Y * size) } else { t }
    }
}

impl TriangleSource for Soup {
    fn len(&self) -> u64 {
        self.len
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        let mut tris = Vec::with_capacity(CHUNK_TRIANGLES.min(self.len as usize));
        let mut ids = Vec::with_capacity(tris.capacity());
        let mut start = 0u64;
        while start < self.len {
            let end = (start + CHUNK_TRIANGLES as u64).min(self.len);
            tris.clear();
            ids.clear();
            for i in start..end {
                tris.push(self.triangle(i));
                ids.push(i as u32);
            }
            f(Chunk { triangles: &tris, ids: &ids })?;
            start = end;
        }
        Ok(())
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct Rng(u64);
impl Rng {
    fn f(&mut self) -> f32 {
        self.0 = splitmix(self.0);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Uniform in [0, 1), 53 bits.
    fn d(&mut self) -> f64 {
        self.0 = splitmix(self.0);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [lo, hi).
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f()
    }
}

/// How far apart [`Copies`] lie: translations spread over a cube of this
/// many base diagonals times the cube root of the copies, so neighbours
/// sit about 0.8 diagonals apart and overlap in part.
const COPY_SPREAD: f64 = 0.8;

/// One copy's rigid transform: a rotation about the base's centre, then a
/// translation (in f64, rounded to f32 once).
#[derive(Clone, Copy, Debug)]
struct Rigid {
    rotation: DMat3,
    centre: DVec3,
    offset: DVec3,
}

impl Rigid {
    fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let p = DVec3::from_array(p.map(f64::from));
        (self.rotation * (p - self.centre) + self.centre + self.offset).as_vec3().to_array()
    }
}

/// `copies` copies of a base scene, each under its own uniformly random
/// rotation and a random translation, deterministic from `seed`: the
/// stand-in for a real scan of many objects (the issue's "copies of the
/// dragon"). The base is read once into memory; the copies are made a
/// chunk at a time.
///
/// Copy k's i-th triangle (i among the base's kept triangles, in order)
/// has id `k × n + i`, n the base's kept triangles. A copy whose f32
/// rounding leaves a triangle of zero area (never seen on real meshes) is
/// dropped and counted in [`Copies::dropped`], its id kept unused.
///
/// ```
/// use mlbvh::TriangleSource;
/// use mlbvh::scene::synthetic::{Copies, Soup};
/// let base = Soup::new(1000, 7);
/// let copies = Copies::new(&base, 5, 1)?;
/// assert_eq!(copies.input_triangles(), 5000);
/// assert_eq!(copies.len() + copies.dropped().total(), 5000);
/// // More copies than 32-bit ids can name is refused.
/// assert!(Copies::new(&Soup::new(1 << 30, 1), 4, 1).is_err());
/// # Ok::<(), mlbvh::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct Copies {
    base: Vec<Triangle>,
    transforms: Vec<Rigid>,
    /// Ids whose transformed triangle has a defect, ascending.
    defective: Vec<u64>,
    dropped: DropStats,
}

impl Copies {
    /// `copies` (at least 1) copies of `base`. Refused with
    /// [`Error::TooManyTriangles`] when `copies × base.len()` passes
    /// [`MAX_TRIANGLE_IDS`], before the base is read.
    pub fn new(base: &dyn TriangleSource, copies: u32, seed: u64) -> Result<Copies> {
        if copies == 0 {
            return Err(Error::InvalidOption { name: "copies", what: "at least one copy".into() });
        }
        let n = base.len();
        if n.checked_mul(copies as u64).is_none_or(|t| t > MAX_TRIANGLE_IDS) {
            return Err(Error::TooManyTriangles { max: MAX_TRIANGLE_IDS });
        }
        let mut tris = Vec::with_capacity(n as usize);
        base.for_each_chunk(&mut |c| {
            tris.extend_from_slice(c.triangles);
            Ok(())
        })?;
        let (lo, hi) = tris.iter().flat_map(|t| t.v).fold(
            (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
            |(lo, hi), v| {
                let v = DVec3::from_array(v.map(f64::from));
                (lo.min(v), hi.max(v))
            },
        );
        let (centre, diagonal) =
            if tris.is_empty() { (DVec3::ZERO, 0.0) } else { ((lo + hi) * 0.5, (hi - lo).length()) };
        let spread = diagonal * COPY_SPREAD * (copies as f64).cbrt();
        let transforms = (0..copies as u64)
            .map(|k| {
                let mut r = Rng(splitmix(seed ^ k.wrapping_mul(0xD1B5_4A32_D192_ED03)));
                // Shoemake's uniform random unit quaternion.
                let (u1, u2, u3) = (r.d(), r.d() * std::f64::consts::TAU, r.d() * std::f64::consts::TAU);
                let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
                let q = DQuat::from_xyzw(a * u2.sin(), a * u2.cos(), b * u3.sin(), b * u3.cos()).normalize();
                let offset = DVec3::new(r.d() - 0.5, r.d() - 0.5, r.d() - 0.5) * spread;
                Rigid { rotation: DMat3::from_quat(q), centre, offset }
            })
            .collect();
        let mut c = Copies { base: tris, transforms, defective: Vec::new(), dropped: DropStats::default() };
        for id in 0..c.input_triangles() {
            match c.triangle(id).defect() {
                Some(Defect::NonFinite) => c.dropped.non_finite += 1,
                Some(Defect::Degenerate) => c.dropped.degenerate += 1,
                None => continue,
            }
            c.defective.push(id);
        }
        Ok(c)
    }

    /// Number of copies.
    pub fn copies(&self) -> u32 {
        self.transforms.len() as u32
    }

    /// The base's kept triangles, which each copy repeats.
    pub fn base_len(&self) -> u64 {
        self.base.len() as u64
    }

    /// The triangle with id `id` (below [`TriangleSource::input_triangles`]),
    /// as transformed, defective or not.
    pub fn triangle(&self, id: u64) -> Triangle {
        let n = self.base.len() as u64;
        let (k, i) = ((id / n) as usize, (id % n) as usize);
        let t = &self.transforms[k];
        Triangle { v: self.base[i].v.map(|v| t.apply(v)) }
    }

    /// Writes every copy as one binary little-endian PLY to `out`: the
    /// scale test's scene file (a scan's copies far past RAM, 12 bytes a
    /// shared vertex and 13 a face). The base's vertices are shared again
    /// (equal bits are one vertex) and written once a copy, transformed as
    /// [`Copies::triangle`] transforms them, so loading the file gives
    /// this scene: the same triangles, ids and drops. Holds only the base.
    /// Returns the bytes written; `progress` sees ("generate", copies
    /// written, copies) twice over, vertices then faces.
    ///
    /// ```
    /// use mlbvh::TriangleSource;
    /// use mlbvh::scene::synthetic::{Copies, Soup};
    /// let copies = Copies::new(&Soup::new(1000, 7), 3, 1)?;
    /// let path = std::env::temp_dir().join(format!("copies-doc-{}.ply", std::process::id()));
    /// let mut f = std::io::BufWriter::new(std::fs::File::create(&path)?);
    /// copies.write_ply(&mut f, &mlbvh::NoProgress)?;
    /// drop(f);
    /// let loaded = mlbvh::Scene::load(&path)?;
    /// assert_eq!(loaded.len(), copies.len());
    /// # std::fs::remove_file(path).ok();
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn write_ply(
        &self,
        out: &mut dyn std::io::Write,
        progress: &dyn crate::Progress,
    ) -> std::io::Result<u64> {
        // The base indexed again: vertices by their bits, in first use.
        let mut index = std::collections::HashMap::new();
        let mut verts: Vec<[f32; 3]> = Vec::new();
        let faces: Vec<[u32; 3]> = self
            .base
            .iter()
            .map(|t| {
                t.v.map(|v| {
                    *index.entry(v.map(f32::to_bits)).or_insert_with(|| {
                        verts.push(v);
                        verts.len() as u32 - 1
                    })
                })
            })
            .collect();
        let (nv, k) = (verts.len() as u64, self.transforms.len() as u64);
        if nv * k > u32::MAX as u64 {
            return Err(std::io::Error::other(format!("{} vertices pass 32-bit indices", nv * k)));
        }
        let header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment mlbvh synthetic::Copies, {k} copies\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             element face {}\nproperty list uchar uint vertex_indices\nend_header\n",
            nv * k,
            faces.len() as u64 * k
        );
        out.write_all(header.as_bytes())?;
        let mut bytes = header.len() as u64;
        let mut buf = Vec::with_capacity(1 << 20);
        for (c, t) in self.transforms.iter().enumerate() {
            for v in &verts {
                buf.extend(t.apply(*v).iter().flat_map(|x| x.to_le_bytes()));
                if buf.len() >= 1 << 20 {
                    out.write_all(&buf)?;
                    bytes += buf.len() as u64;
                    buf.clear();
                }
            }
            progress.update("generate", c as u64 + 1, k);
        }
        for c in 0..k {
            let base = (c * nv) as u32;
            for f in &faces {
                buf.push(3);
                buf.extend(f.iter().flat_map(|&i| (base + i).to_le_bytes()));
                if buf.len() >= 1 << 20 {
                    out.write_all(&buf)?;
                    bytes += buf.len() as u64;
                    buf.clear();
                }
            }
            progress.update("generate", c + 1, k);
        }
        out.write_all(&buf)?;
        Ok(bytes + buf.len() as u64)
    }

    /// Triangles of the copies dropped for a defect of their own.
    pub fn dropped(&self) -> DropStats {
        self.dropped
    }
}

impl TriangleSource for Copies {
    fn len(&self) -> u64 {
        self.input_triangles() - self.defective.len() as u64
    }
    fn input_triangles(&self) -> u64 {
        self.base.len() as u64 * self.transforms.len() as u64
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        let total = self.input_triangles();
        let mut batch = Batch::new(total);
        let mut skip = self.defective.iter().peekable();
        for id in 0..total {
            if skip.next_if_eq(&&id).is_some() {
                continue;
            }
            batch.push(self.triangle(id), id as u32, f)?;
        }
        batch.finish(f)
    }
}

/// Room width (x), depth (z) and storey height, in metres.
const ROOM_W: f32 = 6.0;
const ROOM_D: f32 = 5.0;
const STOREY: f32 = 3.5;
/// Slab and wall thickness.
const SLAB: f32 = 0.15;
const WALL: f32 = 0.2;
/// Rooms per triangle asked for: about 480 triangles of structure a room,
/// the rest (some 600) small tessellated objects.
const TRIANGLES_PER_ROOM: u64 = 1100;

/// A procedural building of about `len` triangles (exactly `len`, ids
/// `0..len`), deterministic from `seed`: floors of a grid of rooms, each
/// room a floor slab (a box of 12 large triangles), thick walls with door
/// openings inside and window openings outside (boxes: long thin
/// triangles), a column at its corner (a 12-sided prism: long thin sides,
/// fan caps), furniture (a table, chairs, a shelf), a stair with an
/// inclined handrail on some floors, and finely tessellated lamps and balls
/// (UV spheres) filling the rest. Around it, triangles spanning much of
/// the building: a plaza and a roof, each one large convex polygon
/// fan-triangulated into long thin triangles, and a balcony slab and rail
/// the building's length on every upper floor. No triangle is degenerate.
///
/// The scene is generated part by part (a part: the plaza, the roof, a
/// floor's balcony, a room); only each part's first id is held.
///
/// ```
/// use mlbvh::TriangleSource;
/// use mlbvh::scene::synthetic::Architecture;
/// let a = Architecture::new(50_000, 1);
/// assert_eq!(a.len(), 50_000);
/// let (floors, x, z) = a.rooms();
/// assert!(floors * x * z >= 40);
/// ```
#[derive(Clone, Debug)]
pub struct Architecture {
    seed: u64,
    floors: u32,
    nx: u32,
    nz: u32,
    /// `starts[p]`: the id of part p's first triangle; the last entry is
    /// the scene's length.
    starts: Vec<u64>,
}

/// Parts before the rooms: the plaza, the roof, then one balcony a floor.
const GLOBAL_PARTS: usize = 2;

impl Architecture {
    /// A building of `len` triangles (at most [`MAX_TRIANGLE_IDS`]).
    pub fn new(len: u64, seed: u64) -> Architecture {
        let len = len.min(MAX_TRIANGLE_IDS);
        let rooms = (len / TRIANGLES_PER_ROOM).max(1);
        // About five rooms across a floor for every floor up, 100 floors
        // at most.
        let floors = ((rooms as f64 / 5.0).cbrt().round() as u64).clamp(1, 100);
        let per_floor = rooms.div_ceil(floors);
        let nx = ((per_floor as f64 * 1.2).sqrt().ceil() as u64).max(1);
        let nz = per_floor.div_ceil(nx).max(1);
        let mut a =
            Architecture { seed, floors: floors as u32, nx: nx as u32, nz: nz as u32, starts: Vec::new() };
        // The structure of every part, counted by generating it.
        let parts = a.parts();
        let mut buf = Vec::new();
        let structure: Vec<u64> = (0..parts)
            .map(|p| {
                buf.clear();
                a.part(p, &mut Emit { out: &mut buf, limit: usize::MAX }, false);
                buf.len() as u64
            })
            .collect();
        let total: u64 = structure.iter().sum();
        // Detail triangles, spread evenly over the rooms.
        let detail = len.saturating_sub(total);
        let nrooms = (parts - a.room_part(0, 0, 0)) as u64;
        let mut starts = Vec::with_capacity(parts + 1);
        let mut at = 0u64;
        for (p, s) in structure.iter().enumerate() {
            starts.push(at);
            let extra = match p.checked_sub(a.room_part(0, 0, 0)) {
                Some(r) => detail / nrooms + u64::from((r as u64) < detail % nrooms),
                None => 0,
            };
            at = (at + s + extra).min(len);
        }
        starts.push(at);
        a.starts = starts;
        a
    }

    /// Floors, rooms along x and rooms along z.
    pub fn rooms(&self) -> (u32, u32, u32) {
        (self.floors, self.nx, self.nz)
    }

    fn parts(&self) -> usize {
        self.room_part(self.floors, 0, 0)
    }

    fn room_part(&self, floor: u32, x: u32, z: u32) -> usize {
        GLOBAL_PARTS
            + self.floors as usize
            + (floor as usize * self.nz as usize + z as usize) * self.nx as usize
            + x as usize
    }

    /// Generates part `p` into `e`; rooms add detail objects until `e` is
    /// full when `detail` is set.
    fn part(&self, p: usize, e: &mut Emit<'_>, detail: bool) {
        let mut r = Rng(splitmix(self.seed ^ (p as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        let (wx, wz, top) = (self.nx as f32 * ROOM_W, self.nz as f32 * ROOM_D, self.floors as f32 * STOREY);
        let centre = Vec3::new(wx * 0.5, 0.0, wz * 0.5);
        match p {
            // The plaza: a 48-gon well past the footprint, below the
            // ground slab.
            0 => {
                let radius = 0.75 * (wx * wx + wz * wz).sqrt();
                e.fan(&ring(centre - Vec3::Y * 0.3, radius, radius, 48, 2.0));
            }
            // The roof: a squircle over the footprint with an overhang,
            // fanned from one vertex.
            1 => {
                let c = centre + Vec3::Y * (top + 0.2);
                e.fan(&ring(c, wx * 0.5 + 1.0, wz * 0.5 + 1.0, 64, 4.0));
            }
            // A floor's balcony along the south face: a slab and a rail the
            // building's length (none on the ground floor).
            p if p < GLOBAL_PARTS + self.floors as usize => {
                let f = (p - GLOBAL_PARTS) as u32;
                if f > 0 {
                    let y = f as f32 * STOREY;
                    e.cuboid(Vec3::new(-0.5, y - SLAB, -1.3), Vec3::new(wx + 0.5, y, -WALL * 0.5 - 0.01));
                    e.cuboid(Vec3::new(-0.5, y + 1.0, -1.25), Vec3::new(wx + 0.5, y + 1.05, -1.2));
                }
            }
            p => {
                let i = p - GLOBAL_PARTS - self.floors as usize;
                let (x, rest) = ((i % self.nx as usize) as u32, i / self.nx as usize);
                let (z, f) = ((rest % self.nz as usize) as u32, (rest / self.nz as usize) as u32);
                self.room(f, x, z, &mut r, e);
                if detail {
                    self.details(f, x, z, &mut r, e);
                }
            }
        }
    }

    fn room(&self, f: u32, ix: u32, iz: u32, r: &mut Rng, e: &mut Emit<'_>) {
        let o = Vec3::new(ix as f32 * ROOM_W, f as f32 * STOREY, iz as f32 * ROOM_D);
        let height = STOREY - SLAB - 0.01;
        // Floor slab, inset a little so neighbours share no face.
        e.cuboid(o + Vec3::new(0.01, -SLAB, 0.01), o + Vec3::new(ROOM_W - 0.01, 0.0, ROOM_D - 0.01));
        // Walls on the west and south sides (and east, north at the edge),
        // between the corner columns.
        let west = |x: f32| (Vec3::new(x, 0.0, 0.0), Vec3::Z, ROOM_D);
        let south = |z: f32| (Vec3::new(0.0, 0.0, z), Vec3::X, ROOM_W);
        let mut walls = vec![(west(0.0), ix == 0), (south(0.0), iz == 0)];
        if ix == self.nx - 1 {
            walls.push((west(ROOM_W), true));
        }
        if iz == self.nz - 1 {
            walls.push((south(ROOM_D), true));
        }
        for ((start, along, length), outside) in walls {
            let openings: Vec<(f32, f32, f32, f32)> = if outside {
                // Windows: (from, to, sill, head) along the wall.
                let n = ((length - 1.0) / 2.0).floor().max(1.0);
                let step = length / n;
                (0..n as u32).map(|k| (k as f32 * step + step * 0.5 - 0.6, 1.2, 0.9, 2.2)).collect()
            } else {
                vec![(r.range(0.5, length - 1.5), 0.9, 0.0, 2.1)]
            };
            e.wall(o + start, along, length, height, &openings);
        }
        let column = |e: &mut Emit<'_>, x: f32, z: f32| {
            e.prism(o + Vec3::new(x, 0.0, z), o + Vec3::new(x, height, z), 0.25, 12);
        };
        column(e, 0.0, 0.0);
        if ix == self.nx - 1 {
            column(e, ROOM_W, 0.0);
        }
        if iz == self.nz - 1 {
            column(e, 0.0, ROOM_D);
        }
        if ix == self.nx - 1 && iz == self.nz - 1 {
            column(e, ROOM_W, ROOM_D);
        }
        // A stair up from one room a floor: 17 steps and a handrail.
        if f + 1 < self.floors && (ix, iz) == ((f * 3) % self.nx, (f * 5 + 1) % self.nz) {
            let (run, rise, z0, z1) = (0.28, STOREY / 18.0, 1.0, 2.2);
            for k in 0..17 {
                let x = 0.5 + k as f32 * run;
                e.cuboid(o + Vec3::new(x, 0.0, z0), o + Vec3::new(x + run, (k + 1) as f32 * rise, z1));
            }
            let rail = Vec3::new(0.5, 0.9, z0 - 0.05);
            e.prism(o + rail, o + rail + Vec3::new(17.0 * run, 17.0 * rise, 0.0), 0.03, 6);
        }
        // A table with four legs.
        let t = o + Vec3::new(r.range(1.5, ROOM_W - 3.0), 0.0, r.range(2.5, ROOM_D - 1.5));
        let (tw, td) = (r.range(1.2, 1.8), r.range(0.7, 1.0));
        e.cuboid(t + Vec3::new(0.0, 0.72, 0.0), t + Vec3::new(tw, 0.76, td));
        for (lx, lz) in [(0.05, 0.05), (tw - 0.1, 0.05), (0.05, td - 0.1), (tw - 0.1, td - 0.1)] {
            e.cuboid(t + Vec3::new(lx, 0.0, lz), t + Vec3::new(lx + 0.05, 0.715, lz + 0.05));
        }
        // Chairs: a seat, a back and four legs each.
        for k in 0..2 + (r.f() * 3.0) as u32 {
            let c = t + Vec3::new(k as f32 * 0.55 - 0.2, 0.0, if k % 2 == 0 { -0.6 } else { td + 0.15 });
            e.cuboid(c + Vec3::new(0.0, 0.43, 0.0), c + Vec3::new(0.45, 0.46, 0.45));
            e.cuboid(c + Vec3::new(0.0, 0.465, 0.4), c + Vec3::new(0.45, 0.95, 0.45));
            for (lx, lz) in [(0.0, 0.0), (0.41, 0.0), (0.0, 0.36), (0.41, 0.36)] {
                e.cuboid(c + Vec3::new(lx, 0.0, lz), c + Vec3::new(lx + 0.04, 0.425, lz + 0.04));
            }
        }
        // A shelf against the north side: two sides and four boards.
        let s = o + Vec3::new(r.range(0.5, ROOM_W - 2.0), 0.0, ROOM_D - WALL * 0.5 - 0.45);
        let sw = r.range(0.8, 1.4);
        e.cuboid(s, s + Vec3::new(0.03, 2.0, 0.4));
        e.cuboid(s + Vec3::new(sw - 0.03, 0.0, 0.0), s + Vec3::new(sw, 2.0, 0.4));
        for k in 0..4 {
            let y = 0.1 + k as f32 * 0.6;
            e.cuboid(s + Vec3::new(0.035, y, 0.0), s + Vec3::new(sw - 0.035, y + 0.025, 0.4));
        }
    }

    /// Small finely tessellated objects, until `e` is full: a lamp under
    /// the ceiling, then balls and bowls on the floor, the table and the
    /// shelf.
    fn details(&self, f: u32, ix: u32, iz: u32, r: &mut Rng, e: &mut Emit<'_>) {
        let o = Vec3::new(ix as f32 * ROOM_W, f as f32 * STOREY, iz as f32 * ROOM_D);
        let lamp = o + Vec3::new(r.range(1.5, ROOM_W - 1.5), STOREY - SLAB - 0.6, r.range(1.5, ROOM_D - 1.5));
        e.sphere(lamp, 0.2, 16, 32);
        while !e.full() {
            let c = o + Vec3::new(r.range(0.4, ROOM_W - 0.4), r.range(0.1, 2.4), r.range(0.4, ROOM_D - 0.4));
            let radius = r.range(0.03, 0.12);
            let stacks = 6 + (r.f() * 6.0) as u32;
            e.sphere(c, radius, stacks, 2 * stacks);
        }
    }
}

/// `n` vertices of the superellipse |x/a|^p + |z/b|^p = 1 around `c`
/// (p > 1: strictly convex, so a fan over it has no zero-area triangle).
fn ring(c: Vec3, a: f32, b: f32, n: u32, p: f32) -> Vec<Vec3> {
    (0..n)
        .map(|k| {
            let t = std::f32::consts::TAU * (k as f32 + 0.5) / n as f32;
            let (s, co) = t.sin_cos();
            let e = 2.0 / p;
            c + Vec3::new(a * co.signum() * co.abs().powf(e), 0.0, b * s.signum() * s.abs().powf(e))
        })
        .collect()
}

/// Triangles of one part, up to `limit`.
struct Emit<'a> {
    out: &'a mut Vec<Triangle>,
    limit: usize,
}

impl Emit<'_> {
    fn full(&self) -> bool {
        self.out.len() >= self.limit
    }
    fn tri(&mut self, a: Vec3, b: Vec3, c: Vec3) {
        if !self.full() {
            self.out.push(Triangle::new(a, b, c));
        }
    }
    fn quad(&mut self, a: Vec3, b: Vec3, c: Vec3, d: Vec3) {
        self.tri(a, b, c);
        self.tri(a, c, d);
    }
    /// A convex polygon as the fan (0, k, k+1).
    fn fan(&mut self, v: &[Vec3]) {
        for k in 1..v.len().saturating_sub(1) {
            self.tri(v[0], v[k], v[k + 1]);
        }
    }
    /// An axis-aligned box: 12 triangles.
    fn cuboid(&mut self, lo: Vec3, hi: Vec3) {
        let p = |x: bool, y: bool, z: bool| {
            Vec3::new(if x { hi.x } else { lo.x }, if y { hi.y } else { lo.y }, if z { hi.z } else { lo.z })
        };
        let (f, t) = (false, true);
        self.quad(p(f, f, f), p(t, f, f), p(t, t, f), p(f, t, f));
        self.quad(p(f, f, t), p(f, t, t), p(t, t, t), p(t, f, t));
        self.quad(p(f, f, f), p(f, t, f), p(f, t, t), p(f, f, t));
        self.quad(p(t, f, f), p(t, f, t), p(t, t, t), p(t, t, f));
        self.quad(p(f, f, f), p(f, f, t), p(t, f, t), p(t, f, f));
        self.quad(p(f, t, f), p(t, t, f), p(t, t, t), p(f, t, t));
    }
    /// A wall of thickness [`WALL`] centred on the line from `start` along
    /// the unit axis `along` (x or z) for `length`, `height` high, with
    /// `openings` (from, width, bottom, top) cut out: full-height piers
    /// between them, a sill below and a lintel above each.
    fn wall(
        &mut self,
        start: Vec3,
        along: Vec3,
        length: f32,
        height: f32,
        openings: &[(f32, f32, f32, f32)],
    ) {
        let across = Vec3::new(along.z, 0.0, along.x) * (WALL * 0.5);
        // Between the corner columns (radius 0.25).
        let (a, b) = (0.2, length - 0.2);
        let piece = |e: &mut Self, u0: f32, u1: f32, y0: f32, y1: f32| {
            let p0 = start + along * u0 - across + Vec3::Y * y0;
            let p1 = start + along * u1 + across + Vec3::Y * y1;
            e.cuboid(p0.min(p1), p0.max(p1));
        };
        let mut u = a;
        for &(from, width, bottom, top) in openings {
            piece(self, u, from, 0.0, height);
            if bottom > 0.0 {
                piece(self, from, from + width, 0.0, bottom);
            }
            piece(self, from, from + width, top, height);
            u = from + width;
        }
        piece(self, u, b, 0.0, height);
    }
    /// A prism of `sides` sides and radius `radius` from `a` to `b`: long
    /// thin side triangles and a fan cap at each end.
    fn prism(&mut self, a: Vec3, b: Vec3, radius: f32, sides: u32) {
        let axis = (b - a).normalize();
        let u = axis.any_orthonormal_vector();
        let v = axis.cross(u);
        let rim = |c: Vec3| -> Vec<Vec3> {
            (0..sides)
                .map(|k| {
                    let (s, co) = (std::f32::consts::TAU * k as f32 / sides as f32).sin_cos();
                    c + (u * co + v * s) * radius
                })
                .collect()
        };
        let (lo, hi) = (rim(a), rim(b));
        for k in 0..sides as usize {
            let j = (k + 1) % sides as usize;
            self.quad(lo[k], lo[j], hi[j], hi[k]);
        }
        self.fan(&lo);
        self.fan(&hi);
    }
    /// A UV sphere: `stacks` bands of `slices`, triangles at the poles.
    fn sphere(&mut self, c: Vec3, radius: f32, stacks: u32, slices: u32) {
        let at = |i: u32, j: u32| {
            let (st, ct) = (std::f32::consts::PI * i as f32 / stacks as f32).sin_cos();
            let (sp, cp) = (std::f32::consts::TAU * j as f32 / slices as f32).sin_cos();
            c + Vec3::new(st * cp, ct, st * sp) * radius
        };
        for j in 0..slices {
            self.tri(at(0, 0), at(1, j), at(1, j + 1));
            for i in 1..stacks - 1 {
                self.quad(at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
            }
            self.tri(at(stacks, 0), at(stacks - 1, j + 1), at(stacks - 1, j));
        }
    }
}

impl TriangleSource for Architecture {
    fn len(&self) -> u64 {
        self.starts.last().copied().unwrap_or(0)
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        let mut batch = Batch::new(self.len());
        let mut part = Vec::new();
        for p in 0..self.starts.len() - 1 {
            let (s, e) = (self.starts[p], self.starts[p + 1]);
            if s == e {
                continue;
            }
            part.clear();
            self.part(p, &mut Emit { out: &mut part, limit: (e - s) as usize }, true);
            debug_assert_eq!(part.len() as u64, e - s);
            for (k, t) in part.iter().enumerate() {
                batch.push(*t, (s + k as u64) as u32, f)?;
            }
        }
        batch.finish(f)
    }
}

/// Triangles and ids gathered into chunks of [`CHUNK_TRIANGLES`] for a
/// generated scene's `for_each_chunk`.
struct Batch {
    tris: Vec<Triangle>,
    ids: Vec<u32>,
}

impl Batch {
    /// Room for one chunk of a scene of `len` triangles.
    fn new(len: u64) -> Batch {
        let cap = CHUNK_TRIANGLES.min(len as usize);
        Batch { tris: Vec::with_capacity(cap), ids: Vec::with_capacity(cap) }
    }
    /// Adds a triangle, handing `f` the chunk once it is full.
    fn push(&mut self, t: Triangle, id: u32, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        self.tris.push(t);
        self.ids.push(id);
        if self.tris.len() == CHUNK_TRIANGLES {
            f(Chunk { triangles: &self.tris, ids: &self.ids })?;
            self.tris.clear();
            self.ids.clear();
        }
        Ok(())
    }
    /// Hands `f` the last, partial chunk.
    fn finish(self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        if self.tris.is_empty() { Ok(()) } else { f(Chunk { triangles: &self.tris, ids: &self.ids }) }
    }
}
