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

/// A reader that went away (`omt-sim objects | head -0`, or a parent script killed before the
/// process printed its summary) is no failure: the binary exits 0 without a panic. With `println!`
/// it panicked ("failed printing to stdout: Broken pipe") and exited 101.
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let mut child = Command::new(omt_tests::bin("omt-sim"))
        .arg("objects")
        .stdin(std::process::Stdio::null())
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("starting omt-sim objects");
    let status = omt_tests::process::wait_exit(&mut child, 60, "omt-sim objects");
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().expect("stderr"), &mut stderr).expect("stderr");
    assert!(status.success(), "{status:?}: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}
