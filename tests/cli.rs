//! The binaries start, answer `--help`, and fail cleanly with the cause on bad input.

use std::process::Command;

use omt_tests::process::output_within;

#[test]
fn every_binary_answers_help() {
    for name in ["omt-sim", "omt-actor", "omt-learner"] {
        let out = output_within(Command::new(omt_tests::bin(name)).arg("--help"), 60, name);
        assert!(out.status.success(), "{name} --help failed: {}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stdout).contains("Usage"), "{name} --help printed no usage");
    }
}

#[test]
fn a_bad_option_exits_non_zero() {
    let out = output_within(Command::new(omt_tests::bin("omt-sim")).arg("--no-such-option"), 60, "omt-sim");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--no-such-option"));
}
