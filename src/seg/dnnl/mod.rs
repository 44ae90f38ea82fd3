//! oneDNN's own C API inside libtorch: a convolution primitive created once per layer and input
//! size, then only executed.
//!
//! The prepacked path through libtorch's `mkldnn::_convolution_pointwise` ([`super::onednn`]) builds
//! oneDNN's descriptors, hashes them and looks the primitive up in oneDNN's cache on every call:
//! about 15 % of a bf16 SRG-YOLO forward on one Zen 5 core (`perf`, docs/benchmarks.md), spent
//! before any arithmetic. oneDNN's API keeps the primitive instead, but libtorch links oneDNN in
//! statically and exports none of it: its functions are local symbols of `libtorch_cpu.so`, listed
//! in the library's full ELF symbol table (`.symtab`) and nowhere else. So we find the library that
//! holds the exported convolution shim (`dladdr`), read its `.symtab` once, and place each oneDNN
//! function at its address in the loaded library (the table's value plus the load bias, the bias
//! taken from the shim's own entry). A libtorch without a symbol table (a stripped build) loses
//! only this path.
//!
//! The declarations (`api.rs`) follow the C headers of oneDNN 3.12 that the pinned libtorch (2.13.0,
//! README.md) ships and was built from; [`Api::load`] refuses any other oneDNN version, and
//! [`super::onednn`] checks every dtype against ATen before a model uses the path.
use std::cell::RefCell;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::Mutex;
use tch::{Kind, Tensor};

use super::onednn::ConvSpec;
use api::*;

mod api;
pub(super) mod elf;

pub(super) use api::found;

/// oneDNN's code for a tensor dtype this path runs.
fn data_type(kind: Kind) -> Option<c_int> {
    match kind {
        Kind::Float => Some(F32),
        Kind::BFloat16 => Some(BF16),
        _ => None,
    }
}

/// Dense channels-last strides of an NCHW size.
fn nhwc_strides([_, c, h, w]: [i64; 4]) -> [i64; 4] {
    [h * w * c, 1, w * c, c]
}

/// Whether `x` is a dense channels-last 4-d tensor of `size` (strides of unit dimensions ignored,
/// as libtorch itself does).
fn is_dense_nhwc(x: &Tensor, size: [i64; 4]) -> bool {
    let want = nhwc_strides(size);
    let stride = x.stride();
    stride.len() == 4 && (0..4).all(|d| size[d] == 1 || stride[d] == want[d])
}

/// One convolution (+ SiLU as oneDNN's `swish` post-op) for one input size: the primitive, its
/// weights reordered into the layout it chose, and what each call needs.
pub(super) struct DirectConv {
    prim: Owned,
    /// The weights in the primitive's own layout (allocated by oneDNN).
    weights: Owned,
    /// A memory object over the bias tensor's storage, and the tensor (kept alive with it).
    bias: Option<(Owned, Tensor)>,
    /// The descriptors of the input and the output (dense channels-last).
    src_md: Owned,
    dst_md: Owned,
    /// Scratchpad bytes per call (user-managed, so concurrent calls never share one).
    scratch: Option<(Owned, usize)>,
    /// The per-call memory objects of the last call, kept for the next (a call that finds them
    /// taken, on another thread, makes its own).
    spare: Mutex<Option<CallMemory>>,
    /// The output's NCHW size.
    out: [i64; 4],
    /// The input's NCHW size.
    input: [i64; 4],
    kind: Kind,
    /// oneDNN's name for the kernel it picked.
    pub(super) implementation: String,
}

// SAFETY: the primitive is only executed (thread-safe in oneDNN with a user-managed scratchpad),
// the weights and bias memories are only read, and each call makes its own src / dst memories.
unsafe impl Send for DirectConv {}
unsafe impl Sync for DirectConv {}

impl std::fmt::Debug for DirectConv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DirectConv")
            .field("out", &self.out)
            .field("implementation", &self.implementation)
            .finish()
    }
}

impl DirectConv {
    /// The primitive for inputs of `size` (NCHW, dense channels-last) and `weight` (dense
    /// `[c2, c1/groups, kh, kw]`, the input's dtype), or `None` where oneDNN is out of reach, refuses
    /// the shapes, or offers only its slow reference kernels.
    pub(super) fn new(size: [i64; 4], weight: &Tensor, bias: Option<&Tensor>, spec: ConvSpec) -> Option<Self> {
        let api = api::get()?;
        let kind = weight.kind();
        let dt = data_type(kind)?;
        let weight = weight.contiguous();
        let (out, wdims) = geometry(size, &weight.size(), spec)?;
        // (dense channels-last only: oneDNN 3.12 offers only its reference kernels for strided
        // views such as a channel slice, measured)
        let src_md = md_strided(api, &size, dt, &nhwc_strides(size))?;
        let dst_md = md_strided(api, &out, dt, &nhwc_strides(out))?;
        let bias = match bias {
            Some(b) => {
                let b = b.contiguous();
                let md = md_strided(api, &[out[1]], data_type(b.kind())?, &[1])?;
                Some((b, md))
            }
            None => None,
        };
        let pd = primitive_desc(api, &src_md, &wdims, dt, bias.as_ref().map(|(_, md)| md), &dst_md, spec)?;
        let implementation = implementation_name(api, &pd)?;
        if implementation.starts_with("ref") {
            return None; // oneDNN's reference loops: far slower than ATen
        }
        let weights = packed_weights(api, &pd, &weight, &wdims, dt)?;
        let scratch = scratchpad(api, &pd)?;
        let bias = match bias {
            Some((b, md)) => Some((memory(api, md.0, b.data_ptr())?, b)),
            None => None,
        };
        let mut prim = std::ptr::null_mut();
        // SAFETY: `pd` is a live primitive descriptor; the primitive copies what it needs
        ok(unsafe { (api.primitive_create)(&mut prim, pd.0) })?;
        Some(Self {
            prim: Owned(prim, api.primitive_destroy),
            weights,
            bias,
            src_md,
            dst_md,
            scratch,
            spare: Mutex::new(None),
            out,
            input: size,
            kind,
            implementation,
        })
    }

    /// Memory objects for one call (their data pointers are set per call).
    fn call_memory(&self, api: &Api) -> Option<CallMemory> {
        let none = std::ptr::null_mut();
        Some(CallMemory {
            src: memory(api, self.src_md.0, none)?,
            dst: memory(api, self.dst_md.0, none)?,
            scratch: match &self.scratch {
                Some((md, _)) => Some(memory(api, md.0, none)?),
                None => None,
            },
        })
    }

    /// The convolution of `x` (the size and dtype this was built for; a strided view, such as a
    /// channel slice, is first copied to dense channels-last) into a new channels-last tensor;
    /// `None` if `x` is not of that size, dtype and device, or oneDNN reports a failure.
    pub(super) fn forward(&self, x: &Tensor) -> Option<Tensor> {
        let api = api::get()?;
        // (oneDNN reads raw memory: another dtype, size or layout would be read as garbage)
        if x.kind() != self.kind || x.device() != tch::Device::Cpu || x.size() != self.input {
            return None;
        }
        let dense;
        let x = if is_dense_nhwc(x, self.input) {
            x
        } else {
            dense = super::to_channels_last(x);
            &dense
        };
        let y = Tensor::empty_strided(self.out, nhwc_strides(self.out), (self.kind, x.device()));
        let spare = self.spare.lock().unwrap_or_else(|p| p.into_inner()).take();
        let mems = match spare {
            Some(m) => m,
            None => self.call_memory(api)?,
        };
        let arg = |arg, memory| ExecArg { arg, memory };
        let mut args = vec![
            arg(ARG_SRC, mems.src.0),
            arg(ARG_WEIGHTS, self.weights.0),
            arg(ARG_DST, mems.dst.0),
        ];
        if let Some((b, _)) = &self.bias {
            args.push(arg(ARG_BIAS, b.0));
        }
        let ran = SCRATCH.with(|buffer| {
            let mut buffer = buffer.borrow_mut();
            // SAFETY: the tensors and the scratch buffer outlive the call, and are as large as
            // the descriptors the memory objects were made with
            unsafe {
                ok((api.memory_set_data_handle)(mems.src.0, x.data_ptr()))?;
                ok((api.memory_set_data_handle)(mems.dst.0, y.data_ptr()))?;
                if let (Some(m), Some((_, bytes))) = (&mems.scratch, &self.scratch) {
                    ok((api.memory_set_data_handle)(m.0, aligned(&mut buffer, *bytes)))?;
                    args.push(arg(ARG_SCRATCHPAD, m.0));
                }
                execute(api, self.prim.0, &args)
            }
        });
        *self.spare.lock().unwrap_or_else(|p| p.into_inner()) = Some(mems);
        ran.map(|()| y)
    }
}

/// The output size (NCHW) of a convolution of an input of `size` by weights of size `wsize`
/// (`[c2, c1/groups, kh, kw]`), and oneDNN's weight dimensions (`[g, c2/g, c1/g, kh, kw]` when
/// grouped); `None` for shapes that do not convolve.
fn geometry(size: [i64; 4], wsize: &[i64], spec: ConvSpec) -> Option<([i64; 4], Vec<i64>)> {
    let &[c2, c1g, kh, kw] = wsize else {
        return None;
    };
    let [n, c1, h, w] = size;
    let g = spec.groups;
    if g < 1 || c1 != c1g * g || c2 % g != 0 {
        return None;
    }
    let ho = (h + 2 * spec.padding[0] - kh) / spec.stride[0] + 1;
    let wo = (w + 2 * spec.padding[1] - kw) / spec.stride[1] + 1;
    if ho < 1 || wo < 1 {
        return None;
    }
    let wdims = if g == 1 {
        vec![c2, c1g, kh, kw]
    } else {
        vec![g, c2 / g, c1g, kh, kw]
    };
    Some(([n, c2, ho, wo], wdims))
}

/// The forward-inference convolution descriptor: weights in whatever layout oneDNN prefers, the
/// SiLU (if any) as a `swish` post-op, a user-managed scratchpad.
fn primitive_desc(
    api: &Api,
    src: &Owned,
    wdims: &[i64],
    dt: c_int,
    bias: Option<&Owned>,
    dst: &Owned,
    spec: ConvSpec,
) -> Option<Owned> {
    // SAFETY: every descriptor is live for the calls; the attribute and post-ops are destroyed
    // once the primitive descriptor (which copies them) exists
    unsafe {
        let mut any_w = std::ptr::null_mut();
        ok((api.md_create_with_tag)(
            &mut any_w,
            wdims.len() as c_int,
            wdims.as_ptr(),
            dt,
            TAG_ANY,
        ))?;
        let any_w = Owned(any_w, api.md_destroy);
        let mut attr = std::ptr::null_mut();
        ok((api.attr_create)(&mut attr))?;
        let attr = Owned(attr, api.attr_destroy);
        ok((api.attr_set_scratchpad_mode)(attr.0, SCRATCHPAD_USER))?;
        if spec.silu {
            let mut po = std::ptr::null_mut();
            ok((api.post_ops_create)(&mut po))?;
            let po = Owned(po, api.post_ops_destroy);
            ok((api.post_ops_append_eltwise)(po.0, ELTWISE_SWISH, 1.0, 0.0))?;
            ok((api.attr_set_post_ops)(attr.0, po.0))?;
        }
        let mut pd = std::ptr::null_mut();
        let dilation = [0i64, 0]; // oneDNN counts dilation from 0
        ok((api.conv_pd_create)(
            &mut pd,
            api.engine,
            FORWARD_INFERENCE,
            CONVOLUTION_DIRECT,
            src.0,
            any_w.0,
            bias.map_or(std::ptr::null_mut(), |m| m.0),
            dst.0,
            spec.stride.as_ptr(),
            dilation.as_ptr(),
            spec.padding.as_ptr(),
            spec.padding.as_ptr(),
            attr.0,
        ))?;
        Some(Owned(pd, api.pd_destroy))
    }
}

/// oneDNN's name for the kernel a primitive descriptor picked (`brg_conv_fwd:avx512_core_bf16`, ...).
fn implementation_name(api: &Api, pd: &Owned) -> Option<String> {
    let mut name: *const c_char = std::ptr::null();
    // SAFETY: the query writes a pointer to a string the descriptor owns; it is copied at once
    unsafe {
        ok((api.pd_query)(
            pd.0,
            QUERY_IMPL_INFO_STR,
            0,
            (&mut name as *mut *const c_char).cast(),
        ))?;
        Some(if name.is_null() {
            String::new()
        } else {
            CStr::from_ptr(name).to_string_lossy().into_owned()
        })
    }
}

/// `weight` (dense, dimensions `wdims`) reordered once into the layout `pd` chose, in memory
/// oneDNN allocates and owns.
fn packed_weights(api: &Api, pd: &Owned, weight: &Tensor, wdims: &[i64], dt: c_int) -> Option<Owned> {
    // SAFETY: the queried descriptor belongs to `pd`, live for the calls; `plain` borrows the
    // weight tensor's data, which outlives the reorder
    unsafe {
        let packed_md = (api.pd_query_md)(pd.0, QUERY_WEIGHTS_MD, 0);
        if packed_md.is_null() {
            return None;
        }
        let weights = memory(api, packed_md, MEMORY_ALLOCATE)?;
        let plain_md = md_dense(api, wdims, dt)?;
        let plain = memory(api, plain_md.0, weight.data_ptr())?;
        let mut rpd = std::ptr::null_mut();
        ok((api.reorder_pd_create)(
            &mut rpd,
            plain_md.0,
            api.engine,
            packed_md,
            api.engine,
            std::ptr::null_mut(),
        ))?;
        let rpd = Owned(rpd, api.pd_destroy);
        let mut reorder = std::ptr::null_mut();
        ok((api.primitive_create)(&mut reorder, rpd.0))?;
        let reorder = Owned(reorder, api.primitive_destroy);
        let args = [
            ExecArg {
                arg: ARG_SRC,
                memory: plain.0,
            },
            ExecArg {
                arg: ARG_DST,
                memory: weights.0,
            },
        ];
        execute(api, reorder.0, &args)?;
        Some(weights)
    }
}

/// The scratchpad a primitive descriptor asks for: its descriptor and size in bytes (`None`
/// inside when it needs none).
fn scratchpad(api: &Api, pd: &Owned) -> Option<Option<(Owned, usize)>> {
    // SAFETY: a query of a live descriptor; the returned descriptor belongs to `pd`
    let bytes = unsafe {
        let md = (api.pd_query_md)(pd.0, QUERY_SCRATCHPAD_MD, 0);
        if md.is_null() {
            0
        } else {
            (api.md_get_size)(md)
        }
    };
    if bytes == 0 {
        return Some(None);
    }
    Some(Some((md_dense(api, &[bytes as i64], U8)?, bytes)))
}

/// The memory objects of one call: source, destination, scratchpad.
struct CallMemory {
    src: Owned,
    dst: Owned,
    scratch: Option<Owned>,
}

thread_local! {
    /// Scratchpad space for the calls on this thread (one runs at a time), grown as needed.
    static SCRATCH: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

/// A 64-byte aligned pointer to at least `bytes` bytes of `buffer` (grown if needed).
fn aligned(buffer: &mut Vec<u8>, bytes: usize) -> *mut c_void {
    const ALIGN: usize = 64;
    if buffer.len() < bytes + ALIGN {
        buffer.resize(bytes + ALIGN, 0);
    }
    let p = buffer.as_mut_ptr();
    // SAFETY: the offset is below ALIGN, and the buffer has `bytes + ALIGN` bytes
    unsafe { p.add(p.align_offset(ALIGN)) }.cast()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn primitives_match_aten() {
        // the pinned pip libtorch keeps its symbol table: the path must be found there
        #[cfg(target_arch = "x86_64")]
        assert!(found(), "oneDNN's API was not found in libtorch_cpu's symbol table");
        if !found() {
            return;
        }
        let _guard = tch::no_grad_guard();
        // (held to AVX2 by the test below, oneDNN has no bf16 convolutions on this CPU)
        let held_to = std::env::var("ONEDNN_MAX_CPU_ISA").ok();
        let kinds: &[(Kind, f64)] = if crate::seg::infer::cpu_has_native_bf16() && held_to.is_none() {
            &[(Kind::Float, 1e-4), (Kind::BFloat16, 5e-2)]
        } else {
            &[(Kind::Float, 1e-4)]
        };
        for &(kind, tol) in kinds {
            // (batch, c1, c2, kernel, stride, groups, bias, silu) on a non-square 11 x 9 map
            for (n, c1, c2, k, s, g, bias, silu) in [
                (1, 8, 16, 3, 2, 1, true, true),
                (2, 16, 16, 3, 1, 16, true, false),
                (1, 8, 4, 1, 1, 1, false, true),
                (3, 12, 6, 3, 1, 3, true, true),
            ] {
                let x = crate::seg::to_channels_last(&Tensor::randn([n, c1, 11, 9], (kind, Device::Cpu)));
                let w = Tensor::randn([c2, c1 / g, k, k], (kind, Device::Cpu)) * 0.2;
                let b = bias.then(|| Tensor::randn([c2], (kind, Device::Cpu)));
                let p = k / 2;
                let spec = ConvSpec {
                    stride: [s, s],
                    padding: [p, p],
                    groups: g,
                    silu,
                };
                let want = x.conv2d(&w, b.as_ref(), [s, s], [p, p], [1, 1], g);
                let want = if silu { want.silu() } else { want };
                let size: [i64; 4] = x.size().try_into().unwrap();
                let conv = DirectConv::new(size, &w, b.as_ref(), spec).expect("oneDNN builds the primitive");
                assert!(!conv.implementation.is_empty());
                if let Some(isa) = &held_to {
                    // the cap took: the kernel is of that ISA, not AVX-512
                    assert!(
                        conv.implementation.contains(&isa.to_ascii_lowercase())
                            && !conv.implementation.contains("avx512"),
                        "held to {isa}, oneDNN picked {}",
                        conv.implementation
                    );
                }
                // twice: the second call reuses the first one's memory objects
                for _ in 0..2 {
                    let got = conv.forward(&x).unwrap();
                    assert_eq!(got.size(), want.size());
                    assert!(
                        is_dense_nhwc(&got, got.size().try_into().unwrap()),
                        "channels-last output"
                    );
                    let err = (got.to_kind(Kind::Float) - want.to_kind(Kind::Float))
                        .abs()
                        .max()
                        .double_value(&[]);
                    assert!(err < tol, "{kind:?} n{n} {c1}->{c2} k{k} s{s} g{g}: max err {err}");
                }
            }
        }
        // an input the primitive was not made for is refused, never read as raw memory
        let w = Tensor::randn([4, 8, 1, 1], (Kind::Float, Device::Cpu));
        let conv = DirectConv::new([1, 8, 6, 5], &w, None, ConvSpec::POINTWISE).unwrap();
        let x = crate::seg::to_channels_last(&Tensor::randn([1, 8, 6, 5], (Kind::Float, Device::Cpu)));
        assert!(conv.forward(&x).is_some());
        assert!(conv.forward(&x.to_kind(Kind::BFloat16)).is_none(), "another dtype");
        let copied = conv
            .forward(&x.contiguous())
            .expect("a channels-first input is copied first");
        assert!(copied.equal(&conv.forward(&x).unwrap()), "channels-first");
        assert!(conv.forward(&x.narrow(2, 0, 5)).is_none(), "another size");
        // shapes oneDNN cannot convolve are refused, not run
        let w = Tensor::randn([4, 3, 5, 5], (Kind::Float, Device::Cpu));
        assert!(
            DirectConv::new([1, 3, 2, 2], &w, None, ConvSpec::POINTWISE).is_none(),
            "5x5 kernel on a 2x2 map"
        );
        assert!(
            DirectConv::new([1, 4, 8, 8], &w, None, ConvSpec::POINTWISE).is_none(),
            "channel mismatch"
        );
    }

    /// The same check with oneDNN held to its AVX2 kernels, in a child process (oneDNN reads the cap
    /// once per process): AVX-512 machines test the kernels AVX2-only CPUs will run.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn primitives_match_aten_held_to_avx2() {
        let child = "USVIEW_DNNL_ISA_CHILD";
        if std::env::var_os(child).is_some() || !found() || !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        crate::util::run_test_in_child(
            "seg::dnnl::tests::primitives_match_aten",
            &[("ONEDNN_MAX_CPU_ISA", "AVX2"), (child, "1")],
            &[],
        );
    }

    #[test]
    fn one_primitive_serves_several_threads() {
        if !found() {
            return;
        }
        let _guard = tch::no_grad_guard();
        let w = Tensor::randn([16, 8, 3, 3], (Kind::Float, Device::Cpu)) * 0.2;
        let spec = ConvSpec {
            padding: [1, 1],
            silu: true,
            ..ConvSpec::POINTWISE
        };
        let conv = DirectConv::new([1, 8, 12, 10], &w, None, spec).unwrap();
        let inputs: Vec<Tensor> = (0..4)
            .map(|_| crate::seg::to_channels_last(&Tensor::randn([1, 8, 12, 10], (Kind::Float, Device::Cpu))))
            .collect();
        let alone: Vec<Tensor> = inputs.iter().map(|x| conv.forward(x).unwrap()).collect();
        // four threads at once on the one primitive: each call keeps its own memory objects and
        // scratchpad, so every answer is the one it gives alone, to the bit
        std::thread::scope(|scope| {
            for (x, want) in inputs.iter().zip(&alone) {
                let conv = &conv;
                let (x, want) = (x.shallow_clone(), want.shallow_clone()); // (a tensor is Send, not Sync)
                scope.spawn(move || {
                    let _guard = tch::no_grad_guard();
                    for _ in 0..25 {
                        assert!(conv.forward(&x).unwrap().equal(&want));
                    }
                });
            }
        });
    }

    #[test]
    fn density_is_read_from_strides() {
        let x = crate::seg::to_channels_last(&Tensor::zeros([1, 8, 5, 4], (Kind::Float, Device::Cpu)));
        assert!(is_dense_nhwc(&x, [1, 8, 5, 4]));
        assert!(!is_dense_nhwc(&x.narrow(1, 4, 4), [1, 4, 5, 4]), "a channel slice");
        assert!(!is_dense_nhwc(&x.contiguous(), [1, 8, 5, 4]), "channels-first");
    }
}
