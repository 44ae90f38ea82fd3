//! The process allocator is mimalloc for Rust and for libtorch alike (`src/lib.rs`): the
//! `override` feature must make the dynamic linker bind libtorch's `malloc` to it. If a change of
//! linker flags or of the crate dropped that, libtorch would silently go back to glibc's heap
//! (about a sixth of a bf16 frame on Zen 5, docs/benchmarks.md, session 29).
use tch::{Device, Kind, Tensor};

fn in_mimalloc_heap(p: *const std::ffi::c_void) -> bool {
    // SAFETY: a query on an address; it reads mimalloc's segment map, not the memory
    unsafe { libmimalloc_sys::mi_is_in_heap_region(p) }
}

#[test]
fn rust_and_libtorch_allocations_come_from_mimalloc() {
    let rust = vec![0u8; 1 << 20];
    assert!(
        in_mimalloc_heap(rust.as_ptr().cast()),
        "a Rust Vec is not in mimalloc's heap"
    );
    // a small and a large tensor, allocated by libtorch's C++ (posix_memalign in c10)
    for n in [64i64, 4 << 20] {
        let t = Tensor::zeros([n], (Kind::Float, Device::Cpu));
        assert!(
            in_mimalloc_heap(t.data_ptr()),
            "libtorch's {n}-float tensor is not in mimalloc's heap"
        );
    }
    // and memory from a plain C malloc call
    // SAFETY: malloc/free of a fresh block
    unsafe {
        let p = libc::malloc(4096);
        assert!(!p.is_null());
        assert!(in_mimalloc_heap(p), "libc::malloc does not resolve to mimalloc");
        libc::free(p);
    }
    // what `bench seg` records
    assert_eq!(usview::util::libtorch_allocator(), "mimalloc");
}
