//! `omt-sim render` and `omt-sim map` write their PNGs, and bad input fails with a message that names
//! the input and the fix.

use std::path::Path;
use std::process::{Command, Output};

fn sim(args: &[&str]) -> Output {
    omt_tests::process::output_within(Command::new(omt_tests::bin("omt-sim")).args(args), 300, "omt-sim")
}

fn is_png(path: &Path) -> bool {
    std::fs::read(path).map(|b| b.len() > 100 && b.starts_with(b"\x89PNG\r\n\x1a\n")).unwrap_or(false)
}

#[test]
fn render_writes_the_view_the_boxes_and_the_grid() {
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().to_str().expect("utf-8 path");
    // `best` needs no knowledge of the layout.
    let o = sim(&[
        "render",
        "--scene",
        "FloorPlan401",
        "best",
        "--out",
        out,
        "--width",
        "200",
        "--height",
        "150",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let printed = String::from_utf8_lossy(&o.stdout);
    let files: Vec<&str> = printed.lines().take(3).collect();
    assert_eq!(files.len(), 3, "{printed}");
    for (f, kind) in files.iter().zip(["_rgb.png", "_boxes.png", "_grid.png"]) {
        assert!(f.ends_with(kind), "{f}");
        assert!(is_png(Path::new(f)), "{f} is not a PNG");
    }
    // An explicit state in x,z,rotation,horizon form, taken from the first file name.
    let name = Path::new(files[0]).file_name().and_then(|n| n.to_str()).expect("file name");
    let parts: Vec<&str> = name.trim_start_matches("FloorPlan401_").split('_').take(4).collect();
    let state = format!("{},{},{},{}", parts[0], parts[1], parts[2], parts[3].replace('m', "-"));
    let o = sim(&["render", "--scene", "FloorPlan401", &state, "--target", "Sink", "--out", out]);
    assert!(o.status.success(), "state {state}: {}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn map_writes_a_png_with_an_optional_path() {
    let dir = tempfile::tempdir().expect("temp dir");
    let file = dir.path().join("map.png");
    let o = sim(&["map", "--scene", "FloorPlan401", "--out", file.to_str().expect("utf-8")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(is_png(&file));
}

#[test]
fn bad_input_names_the_input_and_the_fix() {
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().to_str().expect("utf-8 path");
    let cases: [(&[&str], &[&str]); 7] = [
        (
            &["render", "--scene", "FloorPlan999", "1,1,0,0", "--out", out],
            &["FloorPlan999", "FloorPlan201-230"],
        ),
        (&["render", "--scene", "FloorPlan201", "1,1,7,0", "--out", out], &["1,1,7,0", "rotation"]),
        (&["render", "--scene", "FloorPlan201", "99,99,0,0", "--out", out], &["99,99,0,0", "omt-sim map"]),
        (
            &["render", "--scene", "FloorPlan401", "best", "--target", "Spaceship", "--out", out],
            &["Spaceship", "omt-sim objects"],
        ),
        (&["map", "--scene", "FloorPlan201", "--from", "1,1,0,0"], &["--target"]),
        // Build options checked before any work.
        (
            &["build", "--scenes", "FloorPlan401", "--device", "tpu", "--out", out],
            &["--device", "\"tpu\"", "\"cpu\""],
        ),
        (
            &["build", "--scenes", "FloorPlan401", "--visibility-distance", "0", "--out", out],
            &["--visibility-distance 0", "1.5"],
        ),
    ];
    for (args, needles) in cases {
        let o = sim(args);
        assert!(!o.status.success(), "{args:?} succeeded");
        let err = String::from_utf8_lossy(&o.stderr);
        for n in needles {
            assert!(err.contains(n), "{args:?}: {err:?} lacks {n:?}");
        }
    }
    // Without a CUDA device libtorch can use, `--device cuda` is refused with the fix, before any work.
    if !tch::Cuda::is_available() {
        let o = sim(&["build", "--scenes", "FloorPlan401", "--device", "cuda", "--out", out]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("\"cuda\" was asked for") && err.contains("fix"),
            "{err}"
        );
        assert!(std::fs::read_dir(out).map(|d| d.count()).unwrap_or(0) == 0, "nothing was built");
    }
}

/// The build says which device it encodes on.
#[test]
fn build_logs_its_device() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut build = Command::new(omt_tests::bin("omt-sim"));
    build
        .args([
            "build",
            "--scenes",
            "FloorPlan401",
            "--width",
            "96",
            "--height",
            "72",
            "--input-size",
            "64x48",
        ])
        .args(["--device", "auto", "--out"])
        .arg(dir.path())
        .env("RUST_LOG", "info");
    let o = omt_tests::process::output_within(&mut build, 600, "omt-sim build --device auto");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let want = if tch::Cuda::is_available() {
        "omt-sim build: device cuda:0 ("
    } else {
        "omt-sim build: device cpu ("
    };
    assert!(err.contains(want) && err.contains("libtorch_cuda"), "{err}");
}
