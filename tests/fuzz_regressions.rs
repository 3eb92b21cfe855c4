//! Every input the fuzzers found (fuzz/regressions/<target>/), run through the same entry point
//! as its target (src/fuzzing.rs) in the normal build: it must return promptly, without a panic,
//! and within 1 GiB of address space (this test re-runs itself under `ulimit -v`, as the fuzzer's
//! malloc limit did), so a lying length that becomes an allocation fails here.

use std::time::{Duration, Instant};

const CHILD: &str = "CALVIN_FUZZ_REGRESSION_CHILD";

#[test]
fn every_fuzz_finding_returns_cleanly() {
    if std::env::var_os(CHILD).is_none() {
        let me = std::env::current_exe().unwrap();
        let out = std::process::Command::new("sh")
            .arg("-c")
            .arg("ulimit -v 1048576 && exec \"$0\" --exact every_fuzz_finding_returns_cleanly --nocapture")
            .arg(&me)
            .env(CHILD, "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "under a 1 GiB cap:\n{text}");
        assert!(text.contains("replayed"), "{text}");
        return;
    }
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
            // A hang guard, not a speed test: on 2 loaded cores a slow input may take seconds,
            // a hang never returns.
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "{name}/{}: {:?}",
                e.file_name().to_string_lossy(),
                t0.elapsed()
            );
            n += 1;
        }
    }
    calvin_tool::fuzzing::remove_scratch();
    assert!(n >= 4, "the regression inputs are missing ({n} found)");
    println!("replayed {n} fuzz findings");
}
