//! Tuning of the process allocator (mimalloc, `src/lib.rs`).
//!
//! mimalloc v2 returns freed pages to the OS ("purges" them) 10 ms after they fall empty. A
//! segmentation frame frees its activations at the end and allocates them again at the start of
//! the next, 10 to 70 ms later, so every frame faulted its working set back in and the kernel
//! zeroed it again: about 1900 page faults per 224-px fp32 frame, and 19-22 ms against 15 ms per
//! frame with purging held back (AMD EPYC Zen 5 held to AVX2, the AVX2 stand-in, session 33, docs/benchmarks.md). [`keep_freed_pages`]
//! sets the delay to 1000 ms, mimalloc v3's own default, so a loop that runs faster than once a
//! second keeps its pages; memory still goes back after a second of quiet.
use libmimalloc_sys as mi;

/// mimalloc v2's index of `mi_option_purge_delay` (`mimalloc.h`, `mi_option_e`; the crate exports
/// no constant for it). Checked by the test below against the environment variable it reads.
const PURGE_DELAY: mi::mi_option_t = 15;

/// The purge delay set unless `MIMALLOC_PURGE_DELAY` says otherwise, in milliseconds.
const DELAY_MS: std::os::raw::c_long = 1000;

/// Holds freed pages for 1000 ms before mimalloc returns them to the OS, unless the user
/// set `MIMALLOC_PURGE_DELAY` (which wins). Call once, early in `main`.
pub fn keep_freed_pages() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets one of mimalloc's options; any value is valid for this one.
        unsafe { mi::mi_option_set(PURGE_DELAY, DELAY_MS) };
    }
}

/// Never returns freed pages to the OS in this process, unless the user set
/// `MIMALLOC_PURGE_DELAY` (which wins): for batch work (`train-seg`, `eval-seg`), whose steps
/// take about a second, so that a second's delay still let the pages of one step's activations
/// go back and fault in again, zeroed by the kernel, in the next. A one-epoch `train-seg` of
/// YOLO11n-seg at batch 8 made 391-445 thousand page faults with the 1000 ms delay and 21
/// thousand without purging, at a peak resident size within 4 % (805 against 833 MB), and ran
/// 3-11 % more images a second in three alternated pairs (AMD EPYC Zen 3, one thread, session
/// 39, docs/benchmarks.md). The pages return to the OS when the process ends.
pub fn keep_freed_pages_for_batches() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets one of mimalloc's options; -1 (never) is a valid value for this one.
        unsafe { mi::mi_option_set(PURGE_DELAY, -1) };
    }
}

/// The purge delay mimalloc uses now, in milliseconds (-1: never).
pub fn purge_delay_ms() -> std::os::raw::c_long {
    // SAFETY: reads one of mimalloc's options.
    unsafe { mi::mi_option_get(PURGE_DELAY) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Set in the child process of [`the_option_index_is_the_purge_delay`].
    const CHILD: &str = "USVIEW_ALLOC_CHILD";

    #[test]
    fn keeps_the_users_setting_or_sets_a_second() {
        match std::env::var(CHILD).as_deref() {
            // the child runs with MIMALLOC_PURGE_DELAY=1234: mimalloc read it from index 15
            Ok("user") => {
                keep_freed_pages();
                assert_eq!(purge_delay_ms(), 1234, "the user's MIMALLOC_PURGE_DELAY wins");
                keep_freed_pages_for_batches();
                assert_eq!(purge_delay_ms(), 1234, "for batch work too");
            }
            Ok("unset") => {
                keep_freed_pages();
                assert_eq!(purge_delay_ms(), DELAY_MS);
                keep_freed_pages_for_batches();
                assert_eq!(purge_delay_ms(), -1, "batch work never purges");
            }
            _ => {}
        }
    }

    #[test]
    fn the_option_index_is_the_purge_delay() {
        if std::env::var_os(CHILD).is_some() {
            return;
        }
        let test = "util::alloc::tests::keeps_the_users_setting_or_sets_a_second";
        crate::util::run_test_in_child(test, &[(CHILD, "user"), ("MIMALLOC_PURGE_DELAY", "1234")], &[]);
        crate::util::run_test_in_child(test, &[(CHILD, "unset")], &["MIMALLOC_PURGE_DELAY"]);
    }
}
