//! Encoder speed: milliseconds per view for EfficientNet-Lite0 (and ResNet-50 for comparison) at
//! several input sizes, batch sizes and thread counts, on the CPU.
//!
//! Dataset builds encode every view of every room once; all 120 rooms should build in 30
//! minutes on two cores, and this table shows which input size allows it. Inputs are 400x300
//! views (the renderer's size) resized inside the encoder unless the row says "native". Uses the
//! converted ImageNet weights when deploy/setup.sh has run, else random weights of the same shapes
//! (speed does not depend on the values).
//!
//! Run: `cargo bench -p omt-sim --bench encoder` (add `-- --quick` for one batch size per row).

use std::time::{Duration, Instant};

use omt_sim::encoder::{
    EfficientNetLite0, Encoder, EncoderConfig, EncoderKind, Precision, ResNet50, RgbImage,
    DEFAULT_EFFICIENTNET_WEIGHTS,
};
use tch::{Device, Kind, Tensor};

/// Writes random weights with the network's names and shapes, for machines without the real ones.
fn random_weights(dir: &std::path::Path, kind: EncoderKind) -> std::path::PathBuf {
    let shapes = match kind {
        EncoderKind::EfficientNetLite0 => EfficientNetLite0::weight_shapes(),
        EncoderKind::ResNet50 => ResNet50::weight_shapes(),
    };
    let tensors: Vec<(String, Tensor)> = shapes
        .into_iter()
        .map(|(n, s)| {
            let t = if n.ends_with("running_var") {
                Tensor::ones(s.as_slice(), (Kind::Float, Device::Cpu))
            } else {
                Tensor::randn(s.as_slice(), (Kind::Float, Device::Cpu)) * 0.05
            };
            (n, t)
        })
        .collect();
    let path = dir.join(format!("{}.safetensors", kind.name()));
    Tensor::write_safetensors(&tensors, &path).expect("write random weights");
    path
}

/// A room-like 400x300 view: gradient plus blocks; pixel values do not change the timing.
fn view(seed: usize) -> Vec<u8> {
    let (w, h) = (400, 300);
    let mut px = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let block = ((x / 50 + y / 40 + seed) % 5) as u8 * 40;
            px.extend_from_slice(&[(x * 255 / w) as u8, (y * 255 / h) as u8, block]);
        }
    }
    px
}

/// Process CPU time (user + system, all threads) from /proc/self/stat, in ms; `None` off Linux.
/// Linux reports it in ticks of 1/100 s on every common platform (`CLK_TCK` = 100).
fn cpu_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks * 10.0)
}

/// Wall and CPU milliseconds per view over at least `min_time` (and 2 batches), after a warm-up.
fn ms_per_view(enc: &Encoder, views: &[RgbImage<'_>], min_time: Duration) -> (f64, f64) {
    let _warm_up = enc.encode_batch(views).expect("encode");
    let cpu0 = cpu_ms();
    let start = Instant::now();
    let mut batches = 0;
    while batches < 2 || start.elapsed() < min_time {
        let _features = enc.encode_batch(views).expect("encode");
        batches += 1;
    }
    let n = (batches * views.len()) as f64;
    let wall = start.elapsed().as_secs_f64() * 1e3 / n;
    let cpu = match (cpu0, cpu_ms()) {
        (Some(a), Some(b)) => (b - a) / n,
        _ => f64::NAN,
    };
    (wall, cpu)
}

/// Two workers with one intra-op thread each, the layout a dataset build on two cores uses (one
/// encoder per worker: a tch network is `Send` but not `Sync`). Wall and CPU ms per view overall.
fn two_workers(config: &EncoderConfig, views: &[RgbImage<'_>], min_time: Duration) -> (f64, f64) {
    let barrier = std::sync::Barrier::new(3);
    let (start, cpu0, counts) = std::thread::scope(|s| {
        let workers: Vec<_> = (0..2)
            .map(|_| {
                s.spawn(|| {
                    // The intra-op thread count is per calling thread under OpenMP.
                    tch::set_num_threads(1);
                    let enc = Encoder::load(config).expect("load encoder");
                    let _warm_up = enc.encode_batch(views).expect("encode");
                    barrier.wait();
                    let start = Instant::now();
                    let mut n = 0;
                    while n < 2 * views.len() || start.elapsed() < min_time {
                        let _features = enc.encode_batch(views).expect("encode");
                        n += views.len();
                    }
                    n
                })
            })
            .collect();
        barrier.wait();
        let (start, cpu0) = (Instant::now(), cpu_ms());
        let counts: usize = workers.into_iter().map(|w| w.join().expect("worker")).sum();
        (start, cpu0, counts)
    });
    let n = counts as f64;
    let cpu = match (cpu0, cpu_ms()) {
        (Some(a), Some(b)) => (b - a) / n,
        _ => f64::NAN,
    };
    (start.elapsed().as_secs_f64() * 1e3 / n, cpu)
}

/// A table row: label, network, input size, the views it encodes.
type Row<'a> = (&'static str, EncoderKind, Option<[usize; 2]>, Precision, &'a [RgbImage<'a>]);

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let dir = tempfile::tempdir().expect("temp dir");
    let real = std::path::Path::new(DEFAULT_EFFICIENTNET_WEIGHTS).exists();
    let effnet = if real {
        std::path::PathBuf::from(DEFAULT_EFFICIENTNET_WEIGHTS)
    } else {
        random_weights(dir.path(), EncoderKind::EfficientNetLite0)
    };
    println!(
        "encoder bench, CPU; EfficientNet-Lite0 weights: {}; load average at start: {}",
        if real { "converted ImageNet" } else { "random (run deploy/setup.sh for the real ones)" },
        std::fs::read_to_string("/proc/loadavg").unwrap_or_default().trim()
    );
    println!("each cell: wall ms per view / CPU ms per view (all threads, from /proc/self/stat);");
    println!("threads: 1 or 2 intra-op threads, or 2x1 = two workers encoding at once, 1 thread each");
    let resnet = random_weights(dir.path(), EncoderKind::ResNet50);
    let pixels: Vec<Vec<u8>> = (0..32).map(view).collect();
    let views: Vec<RgbImage<'_>> =
        pixels.iter().map(|p| RgbImage::new(400, 300, p).expect("400x300 view")).collect();
    let square: Vec<u8> = view(0)[..224 * 224 * 3].to_vec();
    let squares: Vec<RgbImage<'_>> =
        (0..32).map(|_| RgbImage::new(224, 224, &square).expect("224")).collect();

    let (lite, resnet50, f32, bf16) =
        (EncoderKind::EfficientNetLite0, EncoderKind::ResNet50, Precision::F32, Precision::Bf16);
    let rows: Vec<Row<'_>> = vec![
        ("lite0 400x300 native", lite, None, f32, &views),
        ("lite0 400x300 -> 320x240", lite, Some([320, 240]), f32, &views),
        ("lite0 400x300 -> 224x168", lite, Some([224, 168]), f32, &views),
        ("lite0 400x300 -> 192x144", lite, Some([192, 144]), f32, &views),
        ("lite0 400x300 -> 160x120", lite, Some([160, 120]), f32, &views),
        ("lite0 224x224 native", lite, None, f32, &squares),
        ("lite0 400x300 native bf16", lite, None, bf16, &views),
        ("lite0 400x300 -> 224x168 bf16", lite, Some([224, 168]), bf16, &views),
        ("lite0 400x300 -> 192x144 bf16", lite, Some([192, 144]), bf16, &views),
        ("resnet50 400x300 native", resnet50, None, f32, &views),
        ("resnet50 224x224 native", resnet50, None, f32, &squares),
    ];
    let batches: &[usize] = if quick { &[8] } else { &[1, 8, 32] };
    let min_time = Duration::from_millis(if quick { 300 } else { 1500 });

    print!("{:<30} {:>7}", "network / input", "threads");
    for b in batches {
        print!(" {:>15}", format!("b={b} wall/cpu"));
    }
    println!();
    for (label, kind, input_size, precision, imgs) in rows {
        let weights = if kind == EncoderKind::ResNet50 { resnet.clone() } else { effnet.clone() };
        let config =
            EncoderConfig { kind, weights: Some(weights), input_size, precision, ..EncoderConfig::default() };
        let enc = Encoder::load(&config).expect("load encoder");
        for mode in ["1", "2", "2x1"] {
            print!("{label:<30} {mode:>7}");
            for &b in batches {
                // ResNet-50 is only for comparison: skip its slowest cells.
                if kind == EncoderKind::ResNet50 && (b == 32 || mode == "2x1") {
                    print!(" {:>15}", "-");
                    continue;
                }
                let (wall, cpu) = match mode {
                    "2x1" => two_workers(&config, &imgs[..b], min_time),
                    _ => {
                        tch::set_num_threads(if mode == "1" { 1 } else { 2 });
                        ms_per_view(&enc, &imgs[..b], min_time)
                    }
                };
                print!(" {:>15}", format!("{wall:.1}/{cpu:.1}"));
            }
            println!();
        }
    }
}
