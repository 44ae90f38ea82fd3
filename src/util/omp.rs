//! Our loops on libtorch's own OpenMP team.
//!
//! libtorch runs its intra-op parallelism on GNU OpenMP (`libgomp`, loaded beside
//! `libtorch_cpu.so`). After each parallel region its workers spin for a while before they sleep,
//! so a thread of our own started next to them competes with a spinning worker for the core: on
//! two cores that made a frame slower, not faster (docs/srg.md). Handing our loop to the same team
//! avoids that: `GOMP_parallel` (the entry point a C compiler emits for `#pragma omp parallel`)
//! runs a function on the calling thread and the team's workers, the ones libtorch just used.
//! The symbols are looked up at run time; where they are missing the loop runs on the calling
//! thread, which is always correct.
use std::ffi::{c_int, c_uint, c_void};
use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

type Parallel = unsafe extern "C" fn(extern "C" fn(*mut c_void), *mut c_void, c_uint, c_uint);
type Query = unsafe extern "C" fn() -> c_int;

struct Gomp {
    parallel: Parallel,
    thread_num: Query,
    num_threads: Query,
}

fn gomp() -> Option<&'static Gomp> {
    static GOMP: OnceLock<Option<Gomp>> = OnceLock::new();
    GOMP.get_or_init(|| {
        let find = |name: &std::ffi::CStr| {
            // SAFETY: `dlsym` with a NUL-terminated name; RTLD_DEFAULT searches the libraries
            // already loaded (libtorch's `libgomp` among them).
            let p = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
            (!p.is_null()).then_some(p)
        };
        let (parallel, thread_num, num_threads) = (
            find(c"GOMP_parallel")?,
            find(c"omp_get_thread_num")?,
            find(c"omp_get_num_threads")?,
        );
        // SAFETY: the three symbols are libgomp's, with these C signatures (libgomp's ABI:
        // `void GOMP_parallel(void (*)(void *), void *, unsigned, unsigned)`, `int omp_...(void)`).
        unsafe {
            Some(Gomp {
                parallel: std::mem::transmute::<*mut c_void, Parallel>(parallel),
                thread_num: std::mem::transmute::<*mut c_void, Query>(thread_num),
                num_threads: std::mem::transmute::<*mut c_void, Query>(num_threads),
            })
        }
    })
    .as_ref()
}

/// A buffer's raw pointer that the parts of a [`parallel_for`] share; each part must write a
/// region of its own, and the buffer is read only after the loop has joined.
pub(crate) struct SharedMut<T = f32>(pub(crate) *mut T);
impl<T> Clone for SharedMut<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SharedMut<T> {}
// SAFETY: the parts write disjoint regions (the contract above) and `parallel_for` joins them all
// before it returns.
unsafe impl<T> Send for SharedMut<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for SharedMut<T> {}

impl<T> SharedMut<T> {
    /// The pointer (a method, so that closures capture the whole `Sync` wrapper).
    pub(crate) fn get(self) -> *mut T {
        self.0
    }
}

/// Whether loops can run on libtorch's OpenMP team here.
#[cfg(test)]
fn available() -> bool {
    gomp().is_some()
}

/// `f` over `0..n` in contiguous parts, one per thread of a team of `threads` (libtorch's
/// OpenMP team; the calling thread is one of them), or all on the calling thread where `threads`
/// is 1, `n` under 2 or OpenMP is not found. Returns when every part is done.
///
/// # Panics
/// If `f` panicked in any part (after all parts have finished).
pub(crate) fn parallel_for(n: usize, threads: usize, f: &(dyn Fn(Range<usize>) + Sync)) {
    let team = threads.min(n);
    let Some(g) = gomp().filter(|_| team > 1) else {
        f(0..n);
        return;
    };
    struct Job<'a> {
        f: &'a (dyn Fn(Range<usize>) + Sync),
        n: usize,
        g: &'a Gomp,
        panicked: AtomicBool,
    }
    extern "C" fn part(data: *mut c_void) {
        // SAFETY: `data` is the `Job` below, alive until `GOMP_parallel` returns.
        let job = unsafe { &*(data as *const Job) };
        // SAFETY: called inside the parallel region, where the queries are defined.
        let (k, t) = unsafe { ((job.g.thread_num)() as usize, (job.g.num_threads)().max(1) as usize) };
        let range = job.n * k / t..job.n * (k + 1) / t;
        if !range.is_empty() && std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (job.f)(range))).is_err() {
            // a panic must not unwind into C; it is reported after the region
            job.panicked.store(true, Ordering::Relaxed);
        }
    }
    let job = Job {
        f,
        n,
        g,
        panicked: AtomicBool::new(false),
    };
    // SAFETY: `part` only reads `job`, which outlives the call; the team joins before it returns.
    unsafe { (g.parallel)(part, &job as *const Job as *mut c_void, team as c_uint, 0) };
    assert!(
        !job.panicked.load(Ordering::Relaxed),
        "a part of a parallel loop panicked"
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn every_index_once_on_any_team_size() {
        for (n, threads) in [(0, 2), (1, 4), (7, 1), (7, 2), (100, 3), (5, 8)] {
            let hits: Vec<AtomicUsize> = (0..n).map(|_| AtomicUsize::new(0)).collect();
            parallel_for(n, threads, &|r| {
                for i in r {
                    hits[i].fetch_add(1, Ordering::Relaxed);
                }
            });
            assert!(
                hits.iter().all(|h| h.load(Ordering::Relaxed) == 1),
                "n {n}, threads {threads}"
            );
        }
    }

    #[test]
    fn runs_on_several_threads_where_libgomp_is_loaded() {
        let _ = tch::Tensor::zeros([1], (tch::Kind::Float, tch::Device::Cpu)); // libtorch (and libgomp) loaded
        if !available() {
            return;
        }
        let ids = std::sync::Mutex::new(std::collections::HashSet::new());
        let parts = AtomicUsize::new(0);
        parallel_for(2, 2, &|_| {
            ids.lock().unwrap().insert(std::thread::current().id());
            parts.fetch_add(1, Ordering::Relaxed);
            std::thread::sleep(std::time::Duration::from_millis(20));
        });
        // two parts on two threads, unless the environment limits the team (OMP_THREAD_LIMIT=1)
        let parts = parts.load(Ordering::Relaxed);
        assert!((1..=2).contains(&parts));
        assert_eq!(ids.lock().unwrap().len(), parts, "each part on its own thread");
    }

    #[test]
    fn a_panicking_part_is_reported_not_unwound_into_c() {
        let r = std::panic::catch_unwind(|| {
            parallel_for(4, 2, &|r| {
                if r.contains(&3) {
                    panic!("part with 3");
                }
            })
        });
        assert!(r.is_err());
    }
}
