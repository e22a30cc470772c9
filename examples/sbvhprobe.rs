use mlbvh::TriangleSource;
fn main() {
    let path = std::env::args().nth(1).unwrap();
    let scene = mlbvh::Scene::load(&path).unwrap();
    let mut tris = Vec::new();
    let mut ids = Vec::new();
    scene.for_each_chunk(&mut |c| { tris.extend_from_slice(c.triangles); ids.extend_from_slice(c.ids); Ok(()) }).unwrap();
    let opt = mlbvh::build::sbvh::SbvhOptions { alpha: std::env::var("ALPHA").map(|a| a.parse().unwrap()).unwrap_or(1e-4), ..Default::default() };
    let t = std::time::Instant::now();
    let cpu = mlbvh::build::sbvh::build_cpu(&tris, &ids, &opt);
    let dc = t.elapsed().as_secs_f64();
    let sc = mlbvh::bvh::validate(&cpu.nodes, &cpu.tris, Some(&ids)).unwrap();
    println!("cpu {:.3} s sah {:.4} refs {} nodes {}", dc, sc.sah, sc.references, sc.nodes);
    let ctx = mlbvh::GpuContext::new(mlbvh::GpuOptions { budget_bytes: 1 << 30, ..Default::default() }).unwrap();
    let t = std::time::Instant::now();
    let gpu = mlbvh::build::sbvh::build_gpu(&ctx, &tris, &ids, &opt).unwrap();
    let dg = t.elapsed().as_secs_f64();
    match mlbvh::bvh::validate(&gpu.nodes, &gpu.tris, Some(&ids)) {
        Ok(sg) => println!("gpu {:.3} s sah {:.4} refs {} nodes {} same={}", dg, sg.sah, sg.references, sg.nodes, gpu == cpu),
        Err(e) => println!("gpu invalid: {e}; nodes {} tris {}", gpu.nodes.len(), gpu.tris.len()),
    }
}
