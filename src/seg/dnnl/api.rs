//! The part of oneDNN's C API this path calls: types, constants, the functions found in
//! libtorch's symbol table, and small owners for what they create.
use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::OnceLock;

use super::elf;

pub(super) type Status = c_int; // dnnl_status_t: 0 is success
pub(super) type Handle = *mut c_void; // every oneDNN object is an opaque pointer

/// `dnnl_exec_arg_t`.
#[repr(C)]
pub(super) struct ExecArg {
    pub(super) arg: c_int,
    pub(super) memory: Handle,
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
pub(super) const CPU_ENGINE: c_int = 1; // dnnl_cpu
pub(super) const STREAM_IN_ORDER: u32 = 1; // dnnl_stream_in_order
pub(super) const F32: c_int = 3; // dnnl_f32
pub(super) const BF16: c_int = 2; // dnnl_bf16
pub(super) const U8: c_int = 6; // dnnl_u8
pub(super) const TAG_ANY: c_int = 1; // dnnl_format_tag_any
pub(super) const FORWARD_INFERENCE: c_int = 96; // dnnl_forward_inference
pub(super) const CONVOLUTION_DIRECT: c_int = 1; // dnnl_convolution_direct
pub(super) const ELTWISE_SWISH: c_int = 0x2c; // dnnl_eltwise_swish: x * sigmoid(alpha x)
pub(super) const SCRATCHPAD_USER: c_int = 1; // dnnl_scratchpad_mode_user
pub(super) const QUERY_IMPL_INFO_STR: c_int = 8; // dnnl_query_impl_info_str
pub(super) const QUERY_WEIGHTS_MD: c_int = 131; // dnnl_query_weights_md
pub(super) const QUERY_SCRATCHPAD_MD: c_int = 136; // dnnl_query_scratchpad_md
pub(super) const ARG_SRC: c_int = 1;
pub(super) const ARG_DST: c_int = 17;
pub(super) const ARG_WEIGHTS: c_int = 33;
pub(super) const ARG_BIAS: c_int = 41;
pub(super) const ARG_SCRATCHPAD: c_int = 80;
pub(super) const MEMORY_ALLOCATE: *mut c_void = usize::MAX as *mut c_void; // DNNL_MEMORY_ALLOCATE
/// The oneDNN these declarations are written against.
pub(super) const VERSION: (c_int, c_int) = (3, 12);

/// The oneDNN functions used here, at their addresses in the loaded libtorch.
pub(super) struct Api {
    pub(super) engine_create: unsafe extern "C" fn(*mut Handle, c_int, usize) -> Status,
    pub(super) stream_create: unsafe extern "C" fn(*mut Handle, Handle, u32) -> Status,
    pub(super) stream_wait: unsafe extern "C" fn(Handle) -> Status,
    pub(super) stream_destroy: unsafe extern "C" fn(Handle) -> Status,
    pub(super) md_create_with_strides:
        unsafe extern "C" fn(*mut Handle, c_int, *const i64, c_int, *const i64) -> Status,
    pub(super) md_create_with_tag: unsafe extern "C" fn(*mut Handle, c_int, *const i64, c_int, c_int) -> Status,
    pub(super) md_destroy: unsafe extern "C" fn(Handle) -> Status,
    pub(super) md_get_size: unsafe extern "C" fn(Handle) -> usize,
    #[allow(clippy::type_complexity)]
    pub(super) conv_pd_create: unsafe extern "C" fn(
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
    pub(super) attr_create: unsafe extern "C" fn(*mut Handle) -> Status,
    pub(super) attr_destroy: unsafe extern "C" fn(Handle) -> Status,
    pub(super) attr_set_post_ops: unsafe extern "C" fn(Handle, Handle) -> Status,
    pub(super) attr_set_scratchpad_mode: unsafe extern "C" fn(Handle, c_int) -> Status,
    pub(super) post_ops_create: unsafe extern "C" fn(*mut Handle) -> Status,
    pub(super) post_ops_destroy: unsafe extern "C" fn(Handle) -> Status,
    pub(super) post_ops_append_eltwise: unsafe extern "C" fn(Handle, c_int, f32, f32) -> Status,
    pub(super) pd_query_md: unsafe extern "C" fn(Handle, c_int, c_int) -> Handle,
    pub(super) pd_query: unsafe extern "C" fn(Handle, c_int, c_int, *mut c_void) -> Status,
    pub(super) pd_destroy: unsafe extern "C" fn(Handle) -> Status,
    pub(super) primitive_create: unsafe extern "C" fn(*mut Handle, Handle) -> Status,
    pub(super) primitive_destroy: unsafe extern "C" fn(Handle) -> Status,
    pub(super) primitive_execute: unsafe extern "C" fn(Handle, Handle, c_int, *const ExecArg) -> Status,
    pub(super) memory_create: unsafe extern "C" fn(*mut Handle, Handle, Handle, *mut c_void) -> Status,
    pub(super) memory_destroy: unsafe extern "C" fn(Handle) -> Status,
    pub(super) reorder_pd_create: unsafe extern "C" fn(*mut Handle, Handle, Handle, Handle, Handle, Handle) -> Status,
    pub(super) memory_set_data_handle: unsafe extern "C" fn(Handle, *mut c_void) -> Status,
    /// The CPU engine every primitive here is created on (never destroyed: it lives as long as
    /// the process, as libtorch's own does).
    pub(super) engine: Handle,
}

// SAFETY: the function pointers are plain code addresses; the engine is only passed to oneDNN,
// whose CPU engine may be used from any thread.
unsafe impl Send for Api {}
unsafe impl Sync for Api {}

/// Every oneDNN function this module calls (looked up by name in [`Api::load`]).
pub(super) const NAMES: [&str; 27] = [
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
pub(super) unsafe fn cast<F: Copy>(p: *const c_void) -> F {
    assert_eq!(std::mem::size_of::<F>(), std::mem::size_of::<*const c_void>());
    std::mem::transmute_copy(&p)
}

pub(super) fn ok(status: Status) -> Option<()> {
    (status == 0).then_some(())
}

/// oneDNN's API, if this libtorch lets us reach it (see the module docs).
pub(super) fn get() -> Option<&'static Api> {
    static API: OnceLock<Option<Api>> = OnceLock::new();
    API.get_or_init(|| Api::load(crate::seg::onednn::SYMBOL)).as_ref()
}

/// Whether oneDNN's own API was found in this process.
pub(in crate::seg) fn found() -> bool {
    get().is_some()
}

thread_local! {
    /// One in-order CPU stream per thread (a stream is not meant to be shared between threads),
    /// destroyed when the thread ends.
    static STREAM: Owned = get().map_or(Owned(std::ptr::null_mut(), no_destroy), |api| {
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

/// A memory descriptor of `dims` (`dt` elements) laid out with `strides`.
pub(super) fn md_strided(api: &Api, dims: &[i64], dt: c_int, strides: &[i64]) -> Option<Owned> {
    let mut md = std::ptr::null_mut();
    // SAFETY: dims and strides have `dims.len()` entries
    ok(unsafe { (api.md_create_with_strides)(&mut md, dims.len() as c_int, dims.as_ptr(), dt, strides.as_ptr()) })?;
    Some(Owned(md, api.md_destroy))
}

/// A memory descriptor of `dims`, dense and row-major.
pub(super) fn md_dense(api: &Api, dims: &[i64], dt: c_int) -> Option<Owned> {
    let mut strides = vec![1i64; dims.len()];
    for d in (0..dims.len().saturating_sub(1)).rev() {
        strides[d] = strides[d + 1] * dims[d + 1];
    }
    md_strided(api, dims, dt, &strides)
}

/// An owned oneDNN object with its destroy function.
pub(super) struct Owned(pub(super) Handle, pub(super) unsafe extern "C" fn(Handle) -> Status);

impl Drop for Owned {
    fn drop(&mut self) {
        if !self.0.is_null() {
            // SAFETY: created by us, destroyed once
            unsafe { (self.1)(self.0) };
        }
    }
}

/// A memory object over `data` (borrowed: the caller keeps it alive while the object is used).
pub(super) fn memory(api: &Api, md: Handle, data: *mut c_void) -> Option<Owned> {
    let mut m = std::ptr::null_mut();
    // SAFETY: `md` is a live descriptor; oneDNN only records the pointer
    ok(unsafe { (api.memory_create)(&mut m, md, api.engine, data) })?;
    Some(Owned(m, api.memory_destroy))
}

/// Runs `prim` with `args` on this thread's stream and waits for it.
pub(super) fn execute(api: &Api, prim: Handle, args: &[ExecArg]) -> Option<()> {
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
