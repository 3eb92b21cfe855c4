//! Every input the fuzzers found (fuzz/regressions/<target>/), run through the same entry point
//! as its target (src/fuzzing.rs) in the normal build: it must return promptly, without a panic.

use std::time::{Duration, Instant};

/// 1 GiB of address space for this test binary (its only test): a lying length that becomes an
/// allocation fails here, as it did under the fuzzer's malloc limit.
fn cap_memory() {
    let lim = libc::rlimit {
        rlim_cur: 1 << 30,
        rlim_max: 1 << 30,
    };
    // SAFETY: setrlimit reads the struct we pass; it touches no memory of ours.
    assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_AS, &lim) }, 0);
}

#[test]
fn every_fuzz_finding_returns_cleanly() {
    cap_memory();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions");
    let mut n = 0;
    for (name, f) in calvin_tool::fuzzing::TARGETS {
        let Ok(rd) = std::fs::read_dir(root.join(name)) else {
            continue;
        };
        for e in rd.flatten() {
            let data = std::fs::read(e.path()).unwrap();
            let t0 = Instant::now();
            f(&data);
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "{name}/{}: {:?}",
                e.file_name().to_string_lossy(),
                t0.elapsed()
            );
            n += 1;
        }
    }
    assert!(n >= 2, "the regression inputs are missing ({n} found)");
}
