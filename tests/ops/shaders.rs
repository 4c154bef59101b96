//! Every kernel family at once: each WGSL module validates with naga and compiles on the
//! adapter; each Rust params struct and bind-group layout equals the shader's (naga
//! reflection); a dispatch whose reach exceeds one of its bindings is refused.
use super::common::*;
use super::decode_loss::DecodeAt;
use super::{norm_param, EPS};
use tgraph::internals::FAMILIES;
use tgraph::ops::attention::{self, SeqIndex};
use tgraph::ops::pair_gather::{PairIndex, PairMode};
use tgraph::ops::{activation, decode_loss, l1_loss, layer_norm, linear};
use tgraph::BatchLayout;
use tgraph::{Tensor, TensorView};

#[test]
fn every_shader_validates_with_naga() {
    for fam in FAMILIES {
        let module = naga::front::wgsl::parse_str(fam.source)
            .unwrap_or_else(|e| panic!("{}.wgsl: {}", fam.name, e.emit_to_string(fam.source)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}.wgsl: {e:?}", fam.name));
        assert!(!module.entry_points.is_empty(), "{} has no entry point", fam.name);
        // Families whose features the adapter lacks are validated, not compiled (the engine
        // never dispatches them there).
        if !engine().features().contains(fam.requires) {
            continue;
        }
        for ep in &module.entry_points {
            // Every entry point must compile into a pipeline on the test adapter.
            let name: &'static str = Box::leak(ep.name.clone().into_boxed_str());
            engine()
                .compile(tgraph::internals::Kernel::new(fam, name))
                .unwrap_or_else(|e| panic!("{}::{}: {e}", fam.name, ep.name));
        }
    }
}

/// The Rust/WGSL seam of every kernel family: the params struct's size and field offsets
/// equal the WGSL uniform struct's at binding 0, and the bind-group layout the engine builds
/// declares each binding as the shader does (uniform, read-only storage, read-write storage).
#[test]
fn params_structs_and_binding_layouts_match_the_wgsl() {
    use naga::{AddressSpace, StorageAccess, TypeInner};
    use tgraph::internals::Bind;
    // Every mismatch of every family, reported together.
    let mut wrong = Vec::new();
    let mut names = std::collections::HashSet::new();
    for fam in FAMILIES {
        if !names.insert(fam.name) {
            wrong.push(format!("two families named {}", fam.name));
        }
        let module = naga::front::wgsl::parse_str(fam.source).unwrap();
        let mut declared = std::collections::BTreeMap::new();
        for (_, var) in module.global_variables.iter() {
            let Some(rb) = &var.binding else { continue };
            let bind = match var.space {
                AddressSpace::Uniform => Some(Bind::Uniform),
                AddressSpace::Storage { access } if access.contains(StorageAccess::STORE) => {
                    Some(Bind::ReadWrite)
                }
                AddressSpace::Storage { .. } => Some(Bind::Read),
                _ => None,
            };
            if rb.group != 0 || bind.is_none() || declared.insert(rb.binding, (bind, var.ty)).is_some() {
                wrong.push(format!("{}: binding {:?} of {:?} in {:?}", fam.name, rb, var.name, var.space));
            }
        }
        let want: Vec<(u32, Option<Bind>)> = declared.iter().map(|(&k, &(b, _))| (k, b)).collect();
        let have: Vec<(u32, Option<Bind>)> =
            fam.layout.iter().enumerate().map(|(k, &b)| (k as u32, Some(b))).collect();
        if have != want {
            wrong.push(format!("{}: the engine's layout {have:?}, the shader's bindings {want:?}", fam.name));
        }
        let Some(&(_, ty)) = declared.get(&0) else {
            wrong.push(format!("{}: no uniform at binding 0", fam.name));
            continue;
        };
        let TypeInner::Struct { members, span } = &module.types[ty].inner else {
            wrong.push(format!("{}: the uniform at binding 0 is not a struct", fam.name));
            continue;
        };
        let wgsl: Vec<(String, usize)> =
            members.iter().map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize)).collect();
        let rust: Vec<(String, usize)> = fam.params.fields.iter().map(|&(n, o)| (n.to_string(), o)).collect();
        if rust != wgsl || fam.params.size != *span as usize {
            wrong.push(format!(
                "{}: {} is {} bytes {rust:?}, the WGSL struct {span} bytes {wgsl:?}",
                fam.name, fam.params.rust_type, fam.params.size
            ));
        }
    }
    assert!(wrong.is_empty(), "the Rust/WGSL seam:\n{}", wrong.join("\n"));
}

/// The recording-time reach check: a dispatch whose invocations could touch bytes past one
/// of its bindings is refused (on lavapipe such an access would be silently dropped).
#[test]
fn dispatches_that_would_overrun_a_binding_are_refused() {
    let e = engine();
    // 7 elements are 2 vec4s: a binding of exactly 28 bytes leaves the second vec4 short.
    let x = Tensor::from_host(e, &[1.0; 7], 7, 1).unwrap();
    let y = Tensor::empty(e, 7, 1).unwrap();
    let mut c = e.commands("test");
    // A host's buffer of exactly 28 bytes.
    let host = e.device().create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: 28,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let exact = Tensor::from_buffer(&host, 7, 1).unwrap();
    let err = activation::leaky_relu(&mut c, 0.01, &exact.view(), &y.view()).unwrap_err();
    assert!(matches!(err, tgraph::Error::Layout { .. }), "{err:?}");
    assert!(err.to_string().contains("activation::leaky_relu"), "{err}");
    assert!(err.to_string().contains("binding 1 covers 28 bytes"), "{err}");
    // Rounded up to whole vec4s it runs.
    activation::leaky_relu(&mut c, 0.01, &x.view(), &y.view()).unwrap();
    // A dense layer whose input view runs past its buffer: 4 rows of 8 in a 16-element buffer.
    let a = e.upload(&[1.0f32; 16]).unwrap();
    let b = e.upload(&[1.0f32; 64]).unwrap();
    let out = e.storage(4 * 64).unwrap();
    let (av, bv) = (TensorView::row_major(&a, 0, 4, 8), TensorView::row_major(&b, 0, 8, 8));
    let err = linear::gemm(&mut c, &av, &bv, &TensorView::row_major(&out, 0, 4, 8), None, false).unwrap_err();
    assert!(err.to_string().contains("binding 1 covers 64 bytes"), "{err}");
    assert_eq!(c.num_dispatches(), 1, "a refused dispatch is not recorded");
    // The fused decode + loss with a dL/dh binding one row short (rows of width 6).
    let layout = BatchLayout::new(&[0, 2, 5], 5).unwrap();
    let ix = PairIndex::new(e, &layout, PairMode::RelativeT).unwrap();
    let (rows, k) = (ix.rows, 6);
    let h = Tensor::from_host(e, &vec![1.0; rows * k], rows, k).unwrap();
    let t = Tensor::from_host(e, &vec![0.0; rows * 3], rows, 3).unwrap();
    let m = Tensor::from_host(e, &vec![1.0; rows], rows, 1).unwrap();
    let s = Tensor::from_host(e, &[1.0, 1.0], 2, 1).unwrap();
    let w = e.upload(&vec![0.5f32; 3 * k + 3]).unwrap();
    // A view of the right shape over a buffer of exactly one row fewer.
    let short = e.upload_kept(&vec![0.0f32; (rows - 1) * k]).unwrap();
    let short = TensorView::row_major(&short, 0, rows, k);
    let part = Tensor::empty(e, decode_loss::partials_len(rows, k), 1).unwrap();
    let lr = l1_loss::LossRows::of_pairs(&ix);
    let inputs = decode_loss::DecodeInputs {
        h: h.view(),
        target: t.view(),
        mask: m.view(),
        scale: s.view(),
        z_offset: 0.0,
    };
    let wt = DecodeAt::dense(k, 0.01).weight(&w, k);
    let err = decode_loss::forward(&mut c, &lr, &inputs, &wt, 1.0, &short, &part.view()).unwrap_err();
    assert!(err.to_string().contains("decode_loss"), "{err}");
    assert!(err.to_string().contains("binding 7 covers"), "{err}");
    decode_loss::forward(&mut c, &lr, &inputs, &wt, 1.0, &h.view(), &part.view()).unwrap();
    assert_eq!(c.num_dispatches(), 3, "a refused dispatch is not recorded");
}

/// A binding shorter than what the dispatch can touch is refused, never overrun.
#[test]
fn short_bindings_are_refused() {
    let e = engine();
    let layout = BatchLayout::new(&[0, 3, 8], 8).unwrap();
    let ix = SeqIndex::new(e, &layout).unwrap();
    let (d, heads) = (8, 2);
    let qkv = Tensor::empty(e, 8, 3 * d).unwrap();
    let y = Tensor::empty(e, 8, d).unwrap();
    let probs = Tensor::empty(e, ix.probs_len(heads), 1).unwrap();
    let short = Tensor::empty(e, ix.probs_len(heads) - 4, 1).unwrap();
    let mut c = e.commands("test");
    attention::forward(&mut c, &ix, heads, &qkv.view(), &probs.view(), &y.view()).unwrap();
    assert!(attention::forward(&mut c, &ix, heads, &qkv.view(), &short.view(), &y.view()).is_err());
    let p = norm_param(&[1.0; 8], &[0.0; 8], &[0.0; 16]);
    let stats = Tensor::empty(e, 8, 2).unwrap();
    let short_y = Tensor::empty(e, 7, d).unwrap();
    // An output in a larger buffer is fine; one of fewer rows is not.
    let wide = TensorView::row_major(qkv.buffer(), 0, 8, d);
    layer_norm::forward(&mut c, &p.values, EPS, &y.view(), &stats.view(), &wide).unwrap();
    assert!(layer_norm::forward(&mut c, &p.values, EPS, &y.view(), &stats.view(), &short_y.view()).is_err());
}
