//! Every pass shader, includes resolved, parses and validates with naga.

#[test]
fn every_shader_validates_with_naga() {
    for spec in mlbvh::gpu::shaders::ALL {
        let src = mlbvh::gpu::shaders::source(spec.name);
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{}: {}", spec.name, e.emit_to_string(&src)));
        let mut v = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        );
        v.validate(&module).unwrap_or_else(|e| panic!("{}: {}", spec.name, e.emit_to_string(&src)));
        let entries: Vec<&str> = module.entry_points.iter().map(|e| e.name.as_str()).collect();
        for e in spec.entries {
            let e = e.split_once('@').map_or(*e, |(n, _)| n);
            assert!(entries.contains(&e), "{}: no entry point {e}", spec.name);
        }
        let bound = module.global_variables.iter().filter(|(_, g)| g.binding.is_some()).count();
        assert_eq!(bound, spec.bindings.len(), "{}: declared bindings differ from the shader's", spec.name);
    }
}
