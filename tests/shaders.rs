//! Every pass shader, includes resolved, parses and validates with naga, and
//! agrees with the host: the entry points and bindings of its
//! `gpu::shaders` handle, and the layouts of `gpu::layout` (size, member
//! names in order, offsets, sizes and scalar kinds), for every struct that
//! crosses the boundary (bound, or registered as written into a `u32`
//! array member by member).

use mlbvh::gpu::layout::{self, Scalar};
use mlbvh::gpu::{Binding, Shader, shaders};
use naga::{AddressSpace, ArraySize, Handle, Module, ScalarKind, StorageAccess, Type, TypeInner};
use std::collections::{BTreeMap, BTreeSet};

fn module(shader: &Shader) -> Module {
    let src = shader.source();
    let module = naga::front::wgsl::parse_str(&src)
        .unwrap_or_else(|e| panic!("{}: {}", shader.name, e.emit_to_string(&src)));
    let mut v =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty());
    v.validate(&module).unwrap_or_else(|e| panic!("{}: {}", shader.name, e.emit_to_string(&src)));
    module
}

#[test]
fn every_shader_validates_with_naga() {
    for shader in shaders::ALL {
        module(shader);
    }
}

#[test]
fn entry_points_match_the_handles() {
    for shader in shaders::ALL {
        let m = module(shader);
        let names: BTreeSet<&str> = m.entry_points.iter().map(|e| e.name.as_str()).collect();
        let declared: BTreeSet<&str> = shader.entries.iter().map(|e| e.name).collect();
        assert_eq!(names, declared, "{}: the shader's entry points differ from the host's", shader.name);
        let has_wg = m.overrides.iter().any(|(_, o)| o.name.as_deref() == Some("WG"));
        for e in shader.entries {
            assert_eq!(e.shader, shader.name, "{e} is listed under {}", shader.name);
            assert!(e.wg.is_none() || has_wg, "{e}: {}.wgsl has no override WG", shader.name);
        }
        // One pipeline per entry, keyed by the handle: no two alike.
        let distinct: BTreeSet<String> = shader.entries.iter().map(|e| e.to_string()).collect();
        assert_eq!(distinct.len(), shader.entries.len(), "{}: an entry is listed twice", shader.name);
    }
    let names: BTreeSet<&str> = shaders::ALL.iter().map(|s| s.name).collect();
    assert_eq!(names.len(), shaders::ALL.len(), "two shaders share a name (the kernel cache's key)");
}

#[test]
fn bindings_match_the_host() {
    for shader in shaders::ALL {
        let m = module(shader);
        let mut seen = BTreeSet::new();
        for (_, g) in m.global_variables.iter() {
            let Some(b) = &g.binding else { continue };
            let name = g.name.as_deref().unwrap_or("?");
            assert_eq!(b.group, 0, "{}: {name} is not in group 0", shader.name);
            let kind = match g.space {
                AddressSpace::Uniform => Binding::Uniform,
                AddressSpace::Storage { access } if access.contains(StorageAccess::STORE) => {
                    Binding::ReadWrite
                }
                AddressSpace::Storage { .. } => Binding::ReadOnly,
                other => panic!("{}: {name} is bound in {other:?}", shader.name),
            };
            let host = shader.bindings.get(b.binding as usize);
            assert_eq!(
                host,
                Some(&kind),
                "{}: binding {} ({name}) is {kind:?} in the shader, {host:?} on the host",
                shader.name,
                b.binding
            );
            assert!(seen.insert(b.binding), "{}: binding {} twice", shader.name, b.binding);
        }
        assert_eq!(
            seen.len(),
            shader.bindings.len(),
            "{}: declared bindings differ from the shader's",
            shader.name
        );
    }
}

/// Every struct reachable from a binding's type: those cross the boundary.
fn bound_structs(m: &Module) -> BTreeMap<String, Handle<Type>> {
    fn walk(m: &Module, ty: Handle<Type>, out: &mut BTreeMap<String, Handle<Type>>) {
        match &m.types[ty].inner {
            TypeInner::Struct { members, .. } => {
                let name = m.types[ty].name.clone().unwrap_or_default();
                if out.insert(name, ty).is_none() {
                    for member in members {
                        walk(m, member.ty, out);
                    }
                }
            }
            TypeInner::Array { base, .. } | TypeInner::BindingArray { base, .. } => walk(m, *base, out),
            _ => {}
        }
    }
    let mut out = BTreeMap::new();
    for (_, g) in m.global_variables.iter().filter(|(_, g)| g.binding.is_some()) {
        walk(m, g.ty, &mut out);
    }
    out
}

/// The scalar kind of a member type, as the registry spells it.
fn scalar_of(inner: &TypeInner, m: &Module) -> Option<Scalar> {
    let s = match inner {
        TypeInner::Scalar(s) | TypeInner::Atomic(s) => *s,
        TypeInner::Vector { scalar, .. } | TypeInner::Matrix { scalar, .. } => *scalar,
        TypeInner::Array { base, .. } => return scalar_of(&m.types[*base].inner, m),
        _ => return None,
    };
    match (s.kind, s.width) {
        (ScalarKind::Uint, 4) => Some(Scalar::U32),
        (ScalarKind::Sint, 4) => Some(Scalar::I32),
        (ScalarKind::Float, 4) => Some(Scalar::F32),
        _ => None,
    }
}

/// Whether `inner` is a runtime-sized array of a struct (whose own layout
/// is checked as a struct the shader binds).
fn runtime_array_of_struct(inner: &TypeInner, m: &Module) -> bool {
    matches!(inner, TypeInner::Array { base, size: ArraySize::Dynamic, .. }
        if matches!(m.types[*base].inner, TypeInner::Struct { .. }))
}

/// Compares the WGSL struct `ty` with its registered Rust twin `l`.
fn compare(shader: &Shader, m: &Module, name: &str, ty: Handle<Type>, l: &layout::Layout) -> Vec<String> {
    let mut failures = Vec::new();
    let TypeInner::Struct { members, span } = &m.types[ty].inner else {
        return vec![format!("{}.wgsl {name} is no struct", shader.name)];
    };
    let at = format!("{}.wgsl {name} / {}", shader.name, l.rust);
    // A struct ending in a runtime-sized array: its part before the array,
    // which is all its Rust twin holds (the array a zero-length field).
    let fixed = match members.last() {
        Some(last) if matches!(m.types[last.ty].inner, TypeInner::Array { size: ArraySize::Dynamic, .. }) => {
            last.offset
        }
        _ => *span,
    };
    if fixed as usize != l.size {
        failures.push(format!("{at}: {fixed} bytes in WGSL, {} in Rust", l.size));
    }
    let wgsl: Vec<&str> = members.iter().map(|x| x.name.as_deref().unwrap_or("?")).collect();
    let rust: Vec<&str> = l.members.iter().map(|x| x.name).collect();
    if wgsl != rust {
        failures.push(format!("{at}: members {wgsl:?} in WGSL, {rust:?} registered"));
        return failures;
    }
    for (w, r) in members.iter().zip(l.members) {
        let inner = &m.types[w.ty].inner;
        let size = inner.size(m.to_ctx()) as usize;
        let scalar = scalar_of(inner, m);
        // A member registered with no scalar is a runtime-sized array of
        // structs, and must be one in WGSL (`size` is then its stride).
        let kind_agrees = match r.scalar {
            Some(_) => scalar == r.scalar,
            None => runtime_array_of_struct(inner, m),
        };
        if (w.offset as usize, size) != (r.offset, r.size) || !kind_agrees {
            let scalar = scalar.map_or("no 4-byte scalar".to_string(), |s| format!("{s:?}"));
            let rust = r.scalar.map_or("a runtime-sized array of structs".to_string(), |s| format!("{s:?}"));
            failures.push(format!(
                "{at}: member {}: offset {}, {size} bytes of {scalar} in WGSL; offset {}, {} bytes of {rust} in Rust",
                r.name, w.offset, r.offset, r.size
            ));
        }
    }
    failures
}

/// The struct named `name` among the types of `m`, bound or not.
fn declared_struct(m: &Module, name: &str) -> Option<Handle<Type>> {
    m.types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name) && matches!(t.inner, TypeInner::Struct { .. }))
        .map(|(h, _)| h)
}

#[test]
fn every_struct_crossing_the_boundary_matches_its_rust_twin() {
    let mut failures = Vec::new();
    for shader in shaders::ALL {
        let m = module(shader);
        let bound = bound_structs(&m);
        for (name, &ty) in &bound {
            match layout::find(shader, name) {
                Some(l) if l.bound => failures.extend(compare(shader, &m, name, ty, l)),
                Some(l) => failures.push(format!(
                    "{}.wgsl binds struct {name}, which gpu::layout registers ({}) as unbound",
                    shader.name, l.rust
                )),
                None => failures.push(format!(
                    "{}.wgsl binds struct {name}, which is not in gpu::layout::ALL for {}",
                    shader.name, shader.name
                )),
            }
        }
        for l in layout::ALL.iter().filter(|l| l.shaders.contains(shader)) {
            if l.bound && !bound.contains_key(l.wgsl) {
                failures.push(format!(
                    "gpu::layout registers {} ({}) for {}.wgsl, which binds no such struct",
                    l.wgsl, l.rust, shader.name
                ));
            } else if !l.bound {
                match declared_struct(&m, l.wgsl) {
                    Some(ty) => failures.extend(compare(shader, &m, l.wgsl, ty, l)),
                    None => failures.push(format!(
                        "gpu::layout registers {} ({}) for {}.wgsl, which declares no such struct",
                        l.wgsl, l.rust, shader.name
                    )),
                }
            }
        }
    }
    assert!(failures.is_empty(), "layouts disagree:\n{}", failures.join("\n"));
}

/// `(name, body)` of every `struct Name { ... }` in a WGSL file, the body
/// with comments and whitespace dropped.
fn structs_in(text: &str) -> Vec<(String, String)> {
    let code: String =
        text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n");
    let mut out = Vec::new();
    let mut rest = code.as_str();
    while let Some(i) = rest.find("struct ") {
        let before = rest[..i].chars().last();
        rest = &rest[i + 7..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let (Some(open), Some(close)) = (rest.find('{'), rest.find('}')) else { break };
        let name = rest[..open].trim().to_string();
        let body: String = rest[open + 1..close].chars().filter(|c| !c.is_whitespace()).collect();
        out.push((name, body));
        rest = &rest[close + 1..];
    }
    out
}

#[test]
fn no_struct_is_declared_in_two_files() {
    let mut by_name: BTreeMap<String, Vec<&str>> = BTreeMap::new();
    let mut by_body: BTreeMap<String, Vec<(&str, String)>> = BTreeMap::new();
    for (file, text) in shaders::FILES {
        for (name, body) in structs_in(text) {
            by_name.entry(name.clone()).or_default().push(file);
            by_body.entry(body).or_default().push((file, name));
        }
    }
    assert!(by_name.contains_key("Node") && by_name.contains_key("Decision"), "{by_name:?}");
    for (name, files) in &by_name {
        // Each pass has its own uniform block, all named Params; the
        // registry pins each per shader.
        assert!(name == "Params" || files.len() == 1, "struct {name} is declared in {files:?}");
    }
    for (body, at) in &by_body {
        assert_eq!(at.len(), 1, "one struct body {{{body}}} is declared in {at:?}");
    }
}
