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
//! The declarations below follow the C headers of oneDNN 3.12 that the pinned libtorch (2.13.0,
//! README.md) ships and was built from; [`Api::load`] refuses any other oneDNN version, and
//! [`super::onednn`] checks every dtype against ATen before a model uses the path.
use std::cell::RefCell;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::{Mutex, OnceLock};
use tch::{Kind, Tensor};

use super::onednn::ConvSpec;

type Status = c_int; // dnnl_status_t: 0 is success
type Handle = *mut c_void; // every oneDNN object is an opaque pointer

/// `dnnl_exec_arg_t`.
#[repr(C)]
struct ExecArg {
    arg: c_int,
    memory: Handle,
}

/// `dnnl_version_t`.
#[repr(C)]
struct Version {
    major: c_int,
    minor: c_int,
    patch: c_int,
    hash: *const c_char,
    cpu_runtime: u32,
    gpu_runtime: u32,
}

// Values from oneDNN 3.12's dnnl_types.h / dnnl_common_types.h.
const CPU_ENGINE: c_int = 1; // dnnl_cpu
const STREAM_IN_ORDER: u32 = 1; // dnnl_stream_in_order
const F32: c_int = 3; // dnnl_f32
const BF16: c_int = 2; // dnnl_bf16
const TAG_ANY: c_int = 1; // dnnl_format_tag_any
const FORWARD_INFERENCE: c_int = 96; // dnnl_forward_inference
const CONVOLUTION_DIRECT: c_int = 1; // dnnl_convolution_direct
const ELTWISE_SWISH: c_int = 0x2c; // dnnl_eltwise_swish: x * sigmoid(alpha x)
const SCRATCHPAD_USER: c_int = 1; // dnnl_scratchpad_mode_user
const QUERY_IMPL_INFO_STR: c_int = 8; // dnnl_query_impl_info_str
const QUERY_WEIGHTS_MD: c_int = 131; // dnnl_query_weights_md
const QUERY_SCRATCHPAD_MD: c_int = 136; // dnnl_query_scratchpad_md
const ARG_SRC: c_int = 1;
const ARG_DST: c_int = 17;
const ARG_WEIGHTS: c_int = 33;
const ARG_BIAS: c_int = 41;
const ARG_SCRATCHPAD: c_int = 80;
const MEMORY_ALLOCATE: *mut c_void = usize::MAX as *mut c_void; // DNNL_MEMORY_ALLOCATE
/// The oneDNN these declarations are written against.
const VERSION: (c_int, c_int) = (3, 12);

/// The oneDNN functions used here, at their addresses in the loaded libtorch.
struct Api {
    engine_create: unsafe extern "C" fn(*mut Handle, c_int, usize) -> Status,
    stream_create: unsafe extern "C" fn(*mut Handle, Handle, u32) -> Status,
    stream_wait: unsafe extern "C" fn(Handle) -> Status,
    stream_destroy: unsafe extern "C" fn(Handle) -> Status,
    md_create_with_strides: unsafe extern "C" fn(*mut Handle, c_int, *const i64, c_int, *const i64) -> Status,
    md_create_with_tag: unsafe extern "C" fn(*mut Handle, c_int, *const i64, c_int, c_int) -> Status,
    md_destroy: unsafe extern "C" fn(Handle) -> Status,
    md_get_size: unsafe extern "C" fn(Handle) -> usize,
    #[allow(clippy::type_complexity)]
    conv_pd_create: unsafe extern "C" fn(
        *mut Handle,
        Handle,
        c_int,
        c_int,
        Handle,
        Handle,
        Handle,
        Handle,
        *const i64,
        *const i64,
        *const i64,
        *const i64,
        Handle,
    ) -> Status,
    attr_create: unsafe extern "C" fn(*mut Handle) -> Status,
    attr_destroy: unsafe extern "C" fn(Handle) -> Status,
    attr_set_post_ops: unsafe extern "C" fn(Handle, Handle) -> Status,
    attr_set_scratchpad_mode: unsafe extern "C" fn(Handle, c_int) -> Status,
    post_ops_create: unsafe extern "C" fn(*mut Handle) -> Status,
    post_ops_destroy: unsafe extern "C" fn(Handle) -> Status,
    post_ops_append_eltwise: unsafe extern "C" fn(Handle, c_int, f32, f32) -> Status,
    pd_query_md: unsafe extern "C" fn(Handle, c_int, c_int) -> Handle,
    pd_query: unsafe extern "C" fn(Handle, c_int, c_int, *mut c_void) -> Status,
    pd_destroy: unsafe extern "C" fn(Handle) -> Status,
    primitive_create: unsafe extern "C" fn(*mut Handle, Handle) -> Status,
    primitive_destroy: unsafe extern "C" fn(Handle) -> Status,
    primitive_execute: unsafe extern "C" fn(Handle, Handle, c_int, *const ExecArg) -> Status,
    memory_create: unsafe extern "C" fn(*mut Handle, Handle, Handle, *mut c_void) -> Status,
    memory_destroy: unsafe extern "C" fn(Handle) -> Status,
    reorder_pd_create: unsafe extern "C" fn(*mut Handle, Handle, Handle, Handle, Handle, Handle) -> Status,
    memory_set_data_handle: unsafe extern "C" fn(Handle, *mut c_void) -> Status,
    /// The CPU engine every primitive here is created on (never destroyed: it lives as long as
    /// the process, as libtorch's own does).
    engine: Handle,
}

// SAFETY: the function pointers are plain code addresses; the engine is only passed to oneDNN,
// whose CPU engine may be used from any thread.
unsafe impl Send for Api {}
unsafe impl Sync for Api {}

/// Every oneDNN function this module calls (looked up by name in [`Api::load`]).
const NAMES: [&str; 27] = [
    "dnnl_engine_create",
    "dnnl_stream_create",
    "dnnl_stream_wait",
    "dnnl_memory_desc_create_with_strides",
    "dnnl_memory_desc_create_with_tag",
    "dnnl_memory_desc_destroy",
    "dnnl_memory_desc_get_size",
    "dnnl_convolution_forward_primitive_desc_create",
    "dnnl_primitive_attr_create",
    "dnnl_primitive_attr_destroy",
    "dnnl_primitive_attr_set_post_ops",
    "dnnl_primitive_attr_set_scratchpad_mode",
    "dnnl_post_ops_create",
    "dnnl_post_ops_destroy",
    "dnnl_post_ops_append_eltwise",
    "dnnl_primitive_desc_query_md",
    "dnnl_primitive_desc_query",
    "dnnl_primitive_desc_destroy",
    "dnnl_primitive_create",
    "dnnl_primitive_destroy",
    "dnnl_primitive_execute",
    "dnnl_memory_create",
    "dnnl_memory_destroy",
    "dnnl_reorder_primitive_desc_create",
    "dnnl_version",
    "dnnl_memory_set_data_handle",
    "dnnl_stream_destroy",
];

impl Api {
    /// The API, if `anchor` (an exported symbol) lives in a library whose symbol table lists every
    /// function above and whose oneDNN reports version [`VERSION`].
    fn load(anchor: &CStr) -> Option<Self> {
        let addrs = elf::resolve(anchor, &NAMES)?;
        // SAFETY: each address is the named oneDNN function inside the loaded libtorch (resolved
        // above against the library's own symbol table); the types are those of oneDNN 3.12's
        // headers, and the version is checked before anything else is called.
        unsafe {
            let at = |name: &str| NAMES.iter().position(|n| *n == name).map(|i| addrs[i] as *const c_void);
            let version: unsafe extern "C" fn() -> *const Version = cast(at("dnnl_version")?);
            let v = version().as_ref()?;
            if (v.major, v.minor) != VERSION {
                return None;
            }
            let mut api = Api {
                engine_create: cast(at("dnnl_engine_create")?),
                stream_create: cast(at("dnnl_stream_create")?),
                stream_wait: cast(at("dnnl_stream_wait")?),
                md_create_with_strides: cast(at("dnnl_memory_desc_create_with_strides")?),
                md_create_with_tag: cast(at("dnnl_memory_desc_create_with_tag")?),
                md_destroy: cast(at("dnnl_memory_desc_destroy")?),
                md_get_size: cast(at("dnnl_memory_desc_get_size")?),
                conv_pd_create: cast(at("dnnl_convolution_forward_primitive_desc_create")?),
                attr_create: cast(at("dnnl_primitive_attr_create")?),
                attr_destroy: cast(at("dnnl_primitive_attr_destroy")?),
                attr_set_post_ops: cast(at("dnnl_primitive_attr_set_post_ops")?),
                attr_set_scratchpad_mode: cast(at("dnnl_primitive_attr_set_scratchpad_mode")?),
                post_ops_create: cast(at("dnnl_post_ops_create")?),
                post_ops_destroy: cast(at("dnnl_post_ops_destroy")?),
                post_ops_append_eltwise: cast(at("dnnl_post_ops_append_eltwise")?),
                pd_query_md: cast(at("dnnl_primitive_desc_query_md")?),
                pd_query: cast(at("dnnl_primitive_desc_query")?),
                pd_destroy: cast(at("dnnl_primitive_desc_destroy")?),
                primitive_create: cast(at("dnnl_primitive_create")?),
                primitive_destroy: cast(at("dnnl_primitive_destroy")?),
                primitive_execute: cast(at("dnnl_primitive_execute")?),
                memory_create: cast(at("dnnl_memory_create")?),
                memory_destroy: cast(at("dnnl_memory_destroy")?),
                reorder_pd_create: cast(at("dnnl_reorder_primitive_desc_create")?),
                memory_set_data_handle: cast(at("dnnl_memory_set_data_handle")?),
                stream_destroy: cast(at("dnnl_stream_destroy")?),
                engine: std::ptr::null_mut(),
            };
            ok((api.engine_create)(&mut api.engine, CPU_ENGINE, 0))?;
            Some(api)
        }
    }
}

/// A function pointer from a code address (`F` is one of the `unsafe extern "C" fn` types above).
///
/// # Safety
/// `p` must be the address of a function of type `F`.
unsafe fn cast<F: Copy>(p: *const c_void) -> F {
    assert_eq!(std::mem::size_of::<F>(), std::mem::size_of::<*const c_void>());
    std::mem::transmute_copy(&p)
}

fn ok(status: Status) -> Option<()> {
    (status == 0).then_some(())
}

/// oneDNN's API, if this libtorch lets us reach it (see the module docs).
fn api() -> Option<&'static Api> {
    static API: OnceLock<Option<Api>> = OnceLock::new();
    API.get_or_init(|| Api::load(super::onednn::SYMBOL)).as_ref()
}

/// Whether oneDNN's own API was found in this process.
pub(super) fn found() -> bool {
    api().is_some()
}

thread_local! {
    /// One in-order CPU stream per thread (a stream is not meant to be shared between threads),
    /// destroyed when the thread ends.
    static STREAM: Owned = api().map_or(Owned(std::ptr::null_mut(), no_destroy), |api| {
        let mut s = std::ptr::null_mut();
        // SAFETY: the engine is live; on failure `s` stays null and execution reports it
        unsafe { (api.stream_create)(&mut s, api.engine, STREAM_IN_ORDER) };
        Owned(s, api.stream_destroy)
    });
}

/// The destroy function of an object that is never made.
unsafe extern "C" fn no_destroy(_: Handle) -> Status {
    0
}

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
pub(super) fn is_dense_nhwc(x: &Tensor, size: [i64; 4]) -> bool {
    let want = nhwc_strides(size);
    let stride = x.stride();
    stride.len() == 4 && (0..4).all(|d| size[d] == 1 || stride[d] == want[d])
}

/// A memory descriptor, destroyed on drop.
struct Md(Handle);

impl Md {
    fn strided(api: &Api, dims: &[i64], dt: c_int, strides: &[i64]) -> Option<Self> {
        let mut md = std::ptr::null_mut();
        // SAFETY: dims and strides have `dims.len()` entries
        ok(unsafe { (api.md_create_with_strides)(&mut md, dims.len() as c_int, dims.as_ptr(), dt, strides.as_ptr()) })?;
        Some(Md(md))
    }

    fn dense(api: &Api, dims: &[i64], dt: c_int) -> Option<Self> {
        let mut strides = vec![1i64; dims.len()];
        for d in (0..dims.len().saturating_sub(1)).rev() {
            strides[d] = strides[d + 1] * dims[d + 1];
        }
        Self::strided(api, dims, dt, &strides)
    }
}

impl Drop for Md {
    fn drop(&mut self) {
        if let Some(api) = api() {
            // SAFETY: created by us, destroyed once
            unsafe { (api.md_destroy)(self.0) };
        }
    }
}

/// An owned oneDNN object with its destroy function.
struct Owned(Handle, unsafe extern "C" fn(Handle) -> Status);

impl Drop for Owned {
    fn drop(&mut self) {
        if !self.0.is_null() {
            // SAFETY: created by us, destroyed once
            unsafe { (self.1)(self.0) };
        }
    }
}

/// A memory object over `data` (borrowed: the caller keeps it alive while the object is used).
fn memory(api: &Api, md: Handle, data: *mut c_void) -> Option<Owned> {
    let mut m = std::ptr::null_mut();
    // SAFETY: `md` is a live descriptor; oneDNN only records the pointer
    ok(unsafe { (api.memory_create)(&mut m, md, api.engine, data) })?;
    Some(Owned(m, api.memory_destroy))
}

/// Runs `prim` with `args` on this thread's stream and waits for it.
fn execute(api: &Api, prim: Handle, args: &[ExecArg]) -> Option<()> {
    let stream = STREAM.with(|s| s.0);
    if stream.is_null() {
        return None;
    }
    // SAFETY: the primitive and every memory in `args` are live for the call
    unsafe {
        ok((api.primitive_execute)(
            prim,
            stream,
            args.len() as c_int,
            args.as_ptr(),
        ))?;
        ok((api.stream_wait)(stream))
    }
}

/// One convolution (+ SiLU as oneDNN's `swish` post-op) for one input size: the primitive, its
/// weights reordered into the layout it chose, and what each call needs.
pub(super) struct DirectConv {
    prim: Owned,
    /// The weights in the primitive's own layout (allocated by oneDNN).
    weights: Owned,
    /// A memory object over `bias_data`'s storage.
    bias: Option<(Owned, Tensor)>,
    src_md: Md,
    dst_md: Md,
    /// Scratchpad bytes per call (user-managed, so concurrent calls never share one).
    scratch: Option<(Md, usize)>,
    /// The per-call memory objects of the last call, kept for the next (a call that finds them
    /// taken, on another thread, makes its own).
    spare: Mutex<Option<CallMemory>>,
    /// The output's NCHW size.
    out: [i64; 4],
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
        let api = api()?;
        let kind = weight.kind();
        let dt = data_type(kind)?;
        let weight = weight.contiguous();
        let &[c2, c1g, kh, kw] = weight.size().as_slice() else {
            return None;
        };
        let [n, c1, h, w] = size;
        let g = spec.groups;
        if c1 != c1g * g || c2 % g != 0 {
            return None;
        }
        let ho = (h + 2 * spec.padding[0] - kh) / spec.stride[0] + 1;
        let wo = (w + 2 * spec.padding[1] - kw) / spec.stride[1] + 1;
        if ho < 1 || wo < 1 {
            return None;
        }
        let out = [n, c2, ho, wo];
        // (dense channels-last only: oneDNN 3.12 offers only its reference kernels for strided
        // views such as a channel slice, measured)
        let src_md = Md::strided(api, &size, dt, &nhwc_strides(size))?;
        let dst_md = Md::strided(api, &out, dt, &nhwc_strides(out))?;
        let wdims: Vec<i64> = if g == 1 {
            vec![c2, c1g, kh, kw]
        } else {
            vec![g, c2 / g, c1g, kh, kw]
        };
        let mut any_w = std::ptr::null_mut();
        // SAFETY: `wdims` has its length in entries
        ok(unsafe { (api.md_create_with_tag)(&mut any_w, wdims.len() as c_int, wdims.as_ptr(), dt, TAG_ANY) })?;
        let any_w = Md(any_w);
        let bias = bias.map(|b| b.contiguous());
        let bias_md = match &bias {
            Some(b) => Some(Md::strided(api, &[c2], data_type(b.kind())?, &[1])?),
            None => None,
        };
        // SAFETY: every descriptor is live; the attribute and post-ops are destroyed once the
        // primitive descriptor (which copies them) exists
        unsafe {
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
                src_md.0,
                any_w.0,
                bias_md.as_ref().map_or(std::ptr::null_mut(), |m| m.0),
                dst_md.0,
                spec.stride.as_ptr(),
                dilation.as_ptr(),
                spec.padding.as_ptr(),
                spec.padding.as_ptr(),
                attr.0,
            ))?;
            let pd = Owned(pd, api.pd_destroy);
            let mut name: *const c_char = std::ptr::null();
            ok((api.pd_query)(
                pd.0,
                QUERY_IMPL_INFO_STR,
                0,
                (&mut name as *mut *const c_char).cast(),
            ))?;
            let implementation = if name.is_null() {
                String::new()
            } else {
                CStr::from_ptr(name).to_string_lossy().into_owned()
            };
            if implementation.starts_with("ref") {
                return None; // oneDNN's reference loops: far slower than ATen
            }
            // the weights, reordered once into the layout this primitive chose
            let packed_md = (api.pd_query_md)(pd.0, QUERY_WEIGHTS_MD, 0);
            if packed_md.is_null() {
                return None;
            }
            let weights = memory(api, packed_md, MEMORY_ALLOCATE)?;
            let plain_md = Md::dense(api, &wdims, dt)?;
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
            execute(
                api,
                reorder.0,
                &[
                    ExecArg {
                        arg: ARG_SRC,
                        memory: plain.0,
                    },
                    ExecArg {
                        arg: ARG_DST,
                        memory: weights.0,
                    },
                ],
            )?;
            let scratch_md = (api.pd_query_md)(pd.0, QUERY_SCRATCHPAD_MD, 0);
            let scratch_bytes = if scratch_md.is_null() {
                0
            } else {
                (api.md_get_size)(scratch_md)
            };
            let scratch = if scratch_bytes > 0 {
                Some((Md::dense(api, &[scratch_bytes as i64], U8)?, scratch_bytes))
            } else {
                None
            };
            let bias = match (bias, bias_md) {
                (Some(b), Some(md)) => {
                    let m = memory(api, md.0, b.data_ptr())?;
                    Some((m, b))
                }
                _ => None,
            };
            let mut prim = std::ptr::null_mut();
            ok((api.primitive_create)(&mut prim, pd.0))?;
            Some(Self {
                prim: Owned(prim, api.primitive_destroy),
                weights,
                bias,
                src_md,
                dst_md,
                scratch,
                spare: Mutex::new(None),
                out,
                kind,
                implementation,
            })
        }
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

    /// The convolution of `x` (dense channels-last, the size and dtype this was built for) into a
    /// new channels-last tensor; `None` if oneDNN reports a failure.
    pub(super) fn forward(&self, x: &Tensor) -> Option<Tensor> {
        let api = api()?;
        debug_assert_eq!(x.kind(), self.kind);
        let y = Tensor::empty_strided(self.out, nhwc_strides(self.out), (self.kind, x.device()));
        let spare = self.spare.lock().unwrap_or_else(|p| p.into_inner()).take();
        let mems = match spare {
            Some(m) => m,
            None => self.call_memory(api)?,
        };
        let ran = SCRATCH.with(|buffer| {
            let mut buffer = buffer.borrow_mut();
            // SAFETY: the tensors and the scratch buffer outlive the call, and are as large as
            // the descriptors the memory objects were made with
            unsafe {
                ok((api.memory_set_data_handle)(mems.src.0, x.data_ptr()))?;
                ok((api.memory_set_data_handle)(mems.dst.0, y.data_ptr()))?;
                let mut args = [
                    ExecArg {
                        arg: ARG_SRC,
                        memory: mems.src.0,
                    },
                    ExecArg {
                        arg: ARG_WEIGHTS,
                        memory: self.weights.0,
                    },
                    ExecArg {
                        arg: ARG_DST,
                        memory: mems.dst.0,
                    },
                    ExecArg {
                        arg: ARG_BIAS,
                        memory: std::ptr::null_mut(),
                    },
                    ExecArg {
                        arg: ARG_SCRATCHPAD,
                        memory: std::ptr::null_mut(),
                    },
                ];
                let mut n = 3;
                if let Some((b, _)) = &self.bias {
                    args[n].memory = b.0;
                    n += 1;
                }
                if let (Some(m), Some((_, bytes))) = (&mems.scratch, &self.scratch) {
                    ok((api.memory_set_data_handle)(m.0, aligned(&mut buffer, *bytes)))?;
                    args[n] = ExecArg {
                        arg: ARG_SCRATCHPAD,
                        memory: m.0,
                    };
                    n += 1;
                }
                execute(api, self.prim.0, &args[..n])
            }
        });
        *self.spare.lock().unwrap_or_else(|p| p.into_inner()) = Some(mems);
        ran.map(|()| y)
    }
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

const U8: c_int = 6; // dnnl_u8

/// Reading a loaded library's full ELF symbol table.
mod elf {
    use std::ffi::CStr;

    /// The load addresses of `names` (each a function in the library that exports `anchor`), or
    /// `None` if any is missing or the library has no readable symbol table.
    pub(super) fn resolve(anchor: &CStr, names: &[&str]) -> Option<Vec<usize>> {
        // SAFETY: dlsym/dladdr read the dynamic linker's tables; `info` is written by dladdr
        let (addr, path) = unsafe {
            let addr = libc::dlsym(libc::RTLD_DEFAULT, anchor.as_ptr());
            if addr.is_null() {
                return None;
            }
            let mut info: libc::Dl_info = std::mem::zeroed();
            if libc::dladdr(addr, &mut info) == 0 || info.dli_fname.is_null() {
                return None;
            }
            (addr as usize, CStr::from_ptr(info.dli_fname).to_owned())
        };
        let path = <std::ffi::OsStr as std::os::unix::ffi::OsStrExt>::from_bytes(path.to_bytes());
        let file = std::fs::File::open(path).ok()?;
        let map = Mapped::new(&file)?;
        let mut want: Vec<&[u8]> = names.iter().map(|n| n.as_bytes()).collect();
        want.push(anchor.to_bytes());
        let values = lookup(map.bytes(), &want)?;
        let bias = addr.checked_sub(*values.last()? as usize)?;
        Some(values[..names.len()].iter().map(|&v| bias + v as usize).collect())
    }

    /// A read-only private mapping of a whole file.
    struct Mapped(*mut libc::c_void, usize);

    impl Mapped {
        fn new(file: &std::fs::File) -> Option<Self> {
            use std::os::fd::AsRawFd;
            let len = usize::try_from(file.metadata().ok()?.len()).ok()?;
            if len == 0 {
                return None;
            }
            // SAFETY: a fresh read-only mapping of an open file; unmapped on drop
            let p = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ,
                    libc::MAP_PRIVATE,
                    file.as_raw_fd(),
                    0,
                )
            };
            (p != libc::MAP_FAILED).then_some(Mapped(p, len))
        }

        fn bytes(&self) -> &[u8] {
            // SAFETY: the mapping is `self.1` bytes long and lives as long as `self`
            unsafe { std::slice::from_raw_parts(self.0 as *const u8, self.1) }
        }
    }

    impl Drop for Mapped {
        fn drop(&mut self) {
            // SAFETY: our own mapping, unmapped once
            unsafe { libc::munmap(self.0, self.1) };
        }
    }

    fn u16_at(b: &[u8], at: usize) -> Option<u16> {
        Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
    }
    fn u32_at(b: &[u8], at: usize) -> Option<u32> {
        Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
    }
    fn u64_at(b: &[u8], at: usize) -> Option<u64> {
        Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
    }

    const SHT_SYMTAB: u32 = 2;
    const STT_FUNC: u8 = 2;

    /// The `st_value` of each defined function named in `want`, from the `.symtab` of the 64-bit
    /// little-endian ELF image `b`; `None` if the image is not one, has no such table, or lacks a
    /// name.
    pub(super) fn lookup(b: &[u8], want: &[&[u8]]) -> Option<Vec<u64>> {
        if b.get(..6)? != b"\x7fELF\x02\x01" {
            return None; // not ELF64, little-endian
        }
        let shoff = usize::try_from(u64_at(b, 0x28)?).ok()?;
        let shentsize = usize::from(u16_at(b, 0x3a)?);
        let shnum = usize::from(u16_at(b, 0x3c)?);
        if shentsize < 64 {
            return None;
        }
        let section = |i: usize| -> Option<(u32, usize, usize, usize, usize)> {
            let at = shoff.checked_add(i.checked_mul(shentsize)?)?;
            Some((
                u32_at(b, at + 4)?,                         // sh_type
                usize::try_from(u64_at(b, at + 24)?).ok()?, // sh_offset
                usize::try_from(u64_at(b, at + 32)?).ok()?, // sh_size
                u32_at(b, at + 40)? as usize,               // sh_link
                usize::try_from(u64_at(b, at + 56)?).ok()?, // sh_entsize
            ))
        };
        let (_, off, size, link, entsize) = (0..shnum).filter_map(section).find(|s| s.0 == SHT_SYMTAB)?;
        if entsize < 24 {
            return None;
        }
        let (_, str_off, str_size, _, _) = section(link)?;
        let strtab = b.get(str_off..str_off.checked_add(str_size)?)?;
        let symtab = b.get(off..off.checked_add(size)?)?;
        let mut found: Vec<Option<u64>> = vec![None; want.len()];
        let mut first = [false; 256];
        for w in want {
            first[usize::from(*w.first()?)] = true;
        }
        for sym in symtab.chunks_exact(entsize) {
            let info = sym[4];
            let shndx = u16::from_le_bytes([sym[6], sym[7]]);
            if info & 0xf != STT_FUNC || shndx == 0 {
                continue;
            }
            let name_at = u32::from_le_bytes(sym[0..4].try_into().ok()?) as usize;
            let Some(rest) = strtab.get(name_at..) else { continue };
            if !rest.first().is_some_and(|&c| first[usize::from(c)]) {
                continue; // (most names are C++ ones, `_Z...`)
            }
            // (a prefix test and the terminator: no scan of the long C++ names)
            if let Some(i) = want
                .iter()
                .position(|w| rest.starts_with(w) && rest.get(w.len()) == Some(&0))
            {
                found[i] = Some(u64::from_le_bytes(sym[8..16].try_into().ok()?));
            }
        }
        found.into_iter().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// A minimal ELF64 image: a symbol table (linked to its string table) holding `syms`
    /// (name, ELF symbol type, value).
    fn tiny_elf(syms: &[(&str, u8, u64)]) -> Vec<u8> {
        let mut strtab = vec![0u8];
        let mut symtab = vec![0u8; 24]; // the null symbol
        for &(name, kind, value) in syms {
            let at = strtab.len() as u32;
            strtab.extend_from_slice(name.as_bytes());
            strtab.push(0);
            let mut s = [0u8; 24];
            s[0..4].copy_from_slice(&at.to_le_bytes());
            s[4] = 0x10 | kind; // global binding
            s[6..8].copy_from_slice(&1u16.to_le_bytes()); // defined in section 1
            s[8..16].copy_from_slice(&value.to_le_bytes());
            symtab.extend_from_slice(&s);
        }
        let str_off = 64;
        let sym_off = str_off + strtab.len();
        let sh_off = sym_off + symtab.len();
        let mut b = vec![0u8; 64];
        b[..6].copy_from_slice(b"\x7fELF\x02\x01");
        b[0x28..0x30].copy_from_slice(&(sh_off as u64).to_le_bytes());
        b[0x3a..0x3c].copy_from_slice(&64u16.to_le_bytes());
        b[0x3c..0x3e].copy_from_slice(&3u16.to_le_bytes());
        b.extend_from_slice(&strtab);
        b.extend_from_slice(&symtab);
        let header = |kind: u32, off: usize, size: usize, link: u32, entsize: u64| {
            let mut h = [0u8; 64];
            h[4..8].copy_from_slice(&kind.to_le_bytes());
            h[24..32].copy_from_slice(&(off as u64).to_le_bytes());
            h[32..40].copy_from_slice(&(size as u64).to_le_bytes());
            h[40..44].copy_from_slice(&link.to_le_bytes());
            h[56..64].copy_from_slice(&entsize.to_le_bytes());
            h
        };
        b.extend_from_slice(&[0u8; 64]); // the null section
        b.extend_from_slice(&header(2, sym_off, symtab.len(), 2, 24)); // .symtab
        b.extend_from_slice(&header(3, str_off, strtab.len(), 0, 0)); // .strtab
        b
    }

    #[test]
    fn the_symbol_table_reader_finds_functions_and_refuses_the_rest() {
        let image = tiny_elf(&[
            ("dnnl_a", 2, 0x1000),
            ("dnnl_ab", 2, 0x2000),
            ("dnnl_obj", 1, 0x3000),
            ("aoti_b", 2, 0x40),
        ]);
        assert_eq!(
            elf::lookup(&image, &[b"dnnl_ab", b"aoti_b", b"dnnl_a"]),
            Some(vec![0x2000, 0x40, 0x1000])
        );
        // a name missing, or present only as data, is no answer
        assert_eq!(elf::lookup(&image, &[b"dnnl_a", b"dnnl_c"]), None);
        assert_eq!(elf::lookup(&image, &[b"dnnl_obj"]), None);
        // anything that is not a whole ELF64 image: None, never a panic
        assert_eq!(elf::lookup(b"not an ELF file at all", &[b"dnnl_a"]), None);
        for cut in [3, 40, 70, image.len() - 1] {
            assert_eq!(elf::lookup(&image[..cut], &[b"dnnl_a"]), None, "cut at {cut}");
        }
    }

    #[test]
    fn primitives_match_aten() {
        // the pinned pip libtorch keeps its symbol table: the path must be found there
        #[cfg(target_arch = "x86_64")]
        assert!(found(), "oneDNN's API was not found in libtorch_cpu's symbol table");
        if !found() {
            return;
        }
        let _guard = tch::no_grad_guard();
        let kinds: &[(Kind, f64)] = if crate::seg::infer::cpu_has_native_bf16() {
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
