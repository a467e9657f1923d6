//! Criterion benchmarks of the Rust hot path (`cargo bench` from the repository root).
//!
//! What is measured, and how:
//!
//! * `fourier_features/*`: Fourier features into a preallocated buffer, a training-size batch
//!   (256 times x 64 frequencies) and the single time of one inference call (1 x 64).
//! * `resample_16x7_100hz_1s/*`: a 16-knot, 7-D chunk over 1 s turned into 100 control steps.
//!   `resample_chunk_*` builds the spline map on every call (allocates); `resampler_apply_into`
//!   applies a map prebuilt with `chunk_resampler` (what the runtime does per chunk, no
//!   allocation); `chunk_resampler_build` is the one-off cost of that map.
//! * `jerk/*`: batch jerk of 1000 x 7 samples, and one `JerkAccumulator::push` of a 7-D sample.
//! * `scheduler/*`: `pop_into` where every measured pop returns a fresh buffered action (a long
//!   chunk is submitted outside the timed region, then popped step by step), and `submit` of an
//!   80 x 4 chunk that replaces the pending plan (8 blended steps), as inference does.
//! * `mcap_logger/log_small_json`: the call time of `McapLogger::log` of
//!   `{"action": [4 floats], "t": ..}` into a zstd MCAP file in a tempdir. Payloads are built
//!   outside the timed region; the writer thread runs in the background and is drained (flushed)
//!   between timed blocks so its queue stays bounded. `mcap_logger/build_payload` is the cost of
//!   building that `serde_json::Value` (done per tick, outside `log`).
//! * `tick/*`: one control tick of the runner at 80 Hz with 4-D actions: `pop_into` (always a
//!   fresh buffered action), clipping to the action bounds `[-1, 1]`, `JerkAccumulator::push` of
//!   the clipped action, building the `/action` payload `{"action": [4], "t": ..}` and `log`.
//!   `pop_log_jerk_4d` is that; `pop_log_jerk_4d_obs39` also builds and logs the `/observation`
//!   payload `{"state": [39], "t": ..}` (a Meta-World state), as the runner does every tick. The
//!   writer thread is drained between timed blocks, as in `mcap_logger/*`.

use criterion::measurement::WallTime;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use elasticflow_core::{
    chunk_resampler, fourier_features_into, jerk, resample_chunk, ActionScheduler, ControlTick,
    Interpolation, JerkAccumulator, LoggerOptions, McapLogger, PopStatus,
};
use serde_json::{json, Value};
use std::hint::black_box;
use std::time::{Duration, Instant};

/// Deterministic pseudo-random values in [-1, 1) (xorshift), so runs are reproducible.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// A smooth `[len, dim]` trajectory (sines of different frequencies per dimension).
fn smooth_traj(len: usize, dim: usize, dt: f64) -> Vec<f32> {
    (0..len * dim)
        .map(|i| {
            let (t, d) = ((i / dim) as f64 * dt, (i % dim) as f64);
            ((1.0 + d) * t).sin() as f32 * 0.5
        })
        .collect()
}

fn bench_fourier(c: &mut Criterion) {
    let mut g = c.benchmark_group("fourier_features");
    let b = values(64, 1).iter().map(|v| v * 8.0).collect::<Vec<_>>();

    let x = values(256, 2);
    let mut out = vec![0.0f32; 256 * 2 * 64];
    g.throughput(Throughput::Elements(256));
    g.bench_function("batch_256x64", |bench| {
        bench.iter(|| fourier_features_into(black_box(&x), black_box(&b), &mut out).unwrap())
    });

    let x1 = [0.37f32];
    let mut out1 = vec![0.0f32; 2 * 64];
    g.throughput(Throughput::Elements(1));
    g.bench_function("single_1x64", |bench| {
        bench.iter(|| fourier_features_into(black_box(&x1), black_box(&b), &mut out1).unwrap())
    });
    g.finish();
}

fn bench_resample(c: &mut Criterion) {
    const K: usize = 16;
    const D: usize = 7;
    const HORIZON_S: f64 = 1.0;
    const HZ: f64 = 100.0;
    let knots = values(K * D, 3);
    let mut g = c.benchmark_group("resample_16x7_100hz_1s");

    for method in [Interpolation::Cubic, Interpolation::Linear] {
        g.bench_function(format!("resample_chunk_{method}"), |bench| {
            bench.iter(|| resample_chunk(black_box(&knots), D, HORIZON_S, HZ, 0.0, method).unwrap())
        });
    }

    g.bench_function("chunk_resampler_build_cubic", |bench| {
        bench.iter(|| {
            chunk_resampler(black_box(K), HORIZON_S, HZ, 0.0, Interpolation::Cubic).unwrap()
        })
    });

    let resampler = chunk_resampler(K, HORIZON_S, HZ, 0.0, Interpolation::Cubic).unwrap();
    let mut out = vec![0.0f32; resampler.num_samples() * D];
    assert_eq!(resampler.num_samples(), 100);
    g.bench_function("resampler_apply_into_cubic", |bench| {
        bench.iter(|| {
            resampler
                .apply_into(black_box(&knots), D, &mut out)
                .unwrap()
        })
    });
    g.finish();
}

fn bench_jerk(c: &mut Criterion) {
    const D: usize = 7;
    let dt = 0.01;
    let traj = smooth_traj(1000, D, dt);
    let mut g = c.benchmark_group("jerk");
    g.throughput(Throughput::Elements(1000));
    g.bench_function("batch_1000x7", |bench| {
        bench.iter(|| jerk(black_box(&traj), 1000, D, dt).unwrap())
    });

    let mut acc = JerkAccumulator::new(D, dt).unwrap();
    let rows: Vec<&[f32]> = traj.chunks_exact(D).collect();
    let mut i = 0usize;
    g.throughput(Throughput::Elements(1));
    g.bench_function("accumulator_push_7d", |bench| {
        bench.iter(|| {
            acc.push(black_box(rows[i % rows.len()])).unwrap();
            i += 1;
        })
    });
    black_box(acc.value());
    g.finish();
}

/// Number of steps submitted at once (outside the timed region) for the pop benchmarks.
const BLOCK: usize = 4096;

/// Runs `iters` iterations as blocks of at most [`BLOCK`]; `block(n)` runs `n` of them, does
/// its untimed set-up and clean-up itself, and returns the time of the measured part.
fn in_blocks(iters: u64, mut block: impl FnMut(u64) -> Duration) -> Duration {
    let mut elapsed = Duration::ZERO;
    let mut left = iters;
    while left > 0 {
        let n = left.min(BLOCK as u64);
        elapsed += block(n);
        left -= n;
    }
    elapsed
}

fn bench_scheduler(c: &mut Criterion) {
    const D: usize = 4;
    const HZ: f64 = 100.0;
    let mut g = c.benchmark_group("scheduler");

    // pop_into: every timed pop is a fresh buffered action of a long pre-submitted chunk.
    let sch = ActionScheduler::new(D, BLOCK, HZ, 0).unwrap();
    let chunk = values(BLOCK * D, 4);
    let mut out = [0.0f32; D];
    let mut step: u64 = 0;
    let mut fresh: u64 = 0;
    let mut popped: u64 = 0;
    g.throughput(Throughput::Elements(1));
    g.bench_function("pop_into_fresh_4d", |bench| {
        bench.iter_custom(|iters| {
            in_blocks(iters, |n| {
                sch.submit(&chunk, BLOCK, step as f64 / HZ).unwrap();
                let start = Instant::now();
                for _ in 0..n {
                    let st = sch.pop_into(black_box(step as f64 / HZ), &mut out).unwrap();
                    fresh += u64::from(st == PopStatus::Fresh);
                    step += 1;
                }
                let elapsed = start.elapsed();
                black_box(&out);
                popped += n;
                elapsed
            })
        })
    });
    assert_eq!(fresh, popped, "every measured pop must be a fresh action");

    // submit: an 80 x 4 chunk replacing the pending plan, 8 steps cross-faded.
    let sch = ActionScheduler::new(D, 256, 80.0, 8).unwrap();
    let chunk = values(80 * D, 5);
    sch.submit(&chunk, 80, 0.0).unwrap();
    g.bench_function("submit_80x4_replace_blend8", |bench| {
        bench.iter(|| sch.submit(black_box(&chunk), 80, black_box(0.0)).unwrap())
    });
    // Only when the benchmark ran (a `cargo bench -- FILTER` that excludes it skips the closure).
    let st = sch.stats();
    assert!(st.chunks == 1 || st.overwritten > 0);
    g.finish();
}

fn action_payload(action: &[f32], t: f64) -> Value {
    json!({"action": action, "t": t})
}

fn bench_logger(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let log = McapLogger::create(dir.path().join("bench.mcap"), LoggerOptions::default()).unwrap();
    let action = values(4, 6);
    let mut t_ns: u64 = 0;
    let mut g = c.benchmark_group("mcap_logger");
    g.throughput(Throughput::Elements(1));
    g.bench_function("log_small_json_zstd", |bench| {
        bench.iter_custom(|iters| {
            in_blocks(iters, |n| {
                let payloads: Vec<Value> = (0..n)
                    .map(|i| action_payload(&action, (t_ns + i) as f64 * 1e-9))
                    .collect();
                let start = Instant::now();
                for p in payloads {
                    log.log("/action", t_ns, p).unwrap();
                    t_ns += 1;
                }
                let elapsed = start.elapsed();
                log.flush().unwrap(); // drain the writer outside the timed region
                elapsed
            })
        })
    });
    // For reference: building that payload (part of the tick, not of `log_small_json_zstd`).
    let mut t = 0.0f64;
    g.bench_function("build_payload", |bench| {
        bench.iter(|| {
            t += 1e-2;
            action_payload(black_box(&action), t)
        })
    });
    g.finish();
    log.close().unwrap();
    assert_eq!(log.stats().written, log.stats().logged);
}

fn observation_payload(state: &[f32], t: f64) -> Value {
    json!({"state": state, "t": t})
}

/// One runner tick (see the module docs); logs a `obs_dim`-D observation too when `Some`.
fn tick_bench(g: &mut criterion::BenchmarkGroup<'_, WallTime>, name: &str, obs_dim: Option<usize>) {
    const D: usize = 4;
    const HZ: f64 = 80.0;
    const PERIOD_NS: u64 = 12_500_000;
    let dir = tempfile::tempdir().unwrap();
    let log = McapLogger::create(dir.path().join("tick.mcap"), LoggerOptions::default()).unwrap();
    let sch = ActionScheduler::new(D, BLOCK, HZ, 0).unwrap();
    // A smooth plan that leaves the bounds now and then, so the clip does something.
    let chunk: Vec<f32> = smooth_traj(BLOCK, D, 1.0 / HZ)
        .iter()
        .map(|v| v * 2.5)
        .collect();
    let obs_dim = obs_dim.unwrap_or(0);
    let observations = values(BLOCK * obs_dim.max(1), 7);
    let mut acc = JerkAccumulator::new(D, 1.0 / HZ).unwrap();
    let mut out = [0.0f32; D];
    let mut step: u64 = 0;
    let mut fresh: u64 = 0;
    let mut clipped: u64 = 0;
    let mut ticks: u64 = 0;
    g.bench_function(name, |bench| {
        bench.iter_custom(|iters| {
            in_blocks(iters, |n| {
                sch.submit(&chunk, BLOCK, step as f64 / HZ).unwrap();
                let start = Instant::now();
                for i in 0..n as usize {
                    let t = step as f64 / HZ;
                    let t_ns = step * PERIOD_NS;
                    let st = sch.pop_into(black_box(t), &mut out).unwrap();
                    fresh += u64::from(st == PopStatus::Fresh);
                    for a in out.iter_mut() {
                        let c = a.clamp(-1.0, 1.0);
                        clipped += u64::from(c != *a);
                        *a = c;
                    }
                    acc.push(&out).unwrap();
                    log.log("/action", t_ns, action_payload(&out, t)).unwrap();
                    if obs_dim > 0 {
                        let state = &observations[i * obs_dim..(i + 1) * obs_dim];
                        log.log("/observation", t_ns, observation_payload(state, t))
                            .unwrap();
                    }
                    step += 1;
                }
                let elapsed = start.elapsed();
                log.flush().unwrap(); // drain the writer outside the timed region
                ticks += n;
                elapsed
            })
        })
    });
    assert_eq!(fresh, ticks, "every measured tick must pop a fresh action");
    assert!(ticks == 0 || clipped > 0, "the clip must be exercised");
    black_box(acc.value());
    log.close().unwrap();
    let per_tick = if obs_dim > 0 { 2 } else { 1 };
    assert_eq!(log.stats().written, ticks * per_tick);
}

/// The runner's actual tick path: `ControlTick::begin` (pop, clamp, jerk) and
/// `ControlTick::log_step` (`/action`, 39-D `/observation`, `/timing`).
fn control_tick_bench(g: &mut criterion::BenchmarkGroup<'_, WallTime>) {
    const D: usize = 4;
    const S: usize = 39;
    const HZ: f64 = 80.0;
    const PERIOD_NS: u64 = 12_500_000;
    let dir = tempfile::tempdir().unwrap();
    let log = McapLogger::create(dir.path().join("ct.mcap"), LoggerOptions::default()).unwrap();
    let sch = ActionScheduler::new(D, BLOCK, HZ, 0).unwrap();
    let chunk: Vec<f32> = smooth_traj(BLOCK, D, 1.0 / HZ)
        .iter()
        .map(|v| v * 2.5)
        .collect();
    let observations = values(BLOCK * S, 11);
    let mut tick = ControlTick::new(&[-1.0; D], &[1.0; D], HZ).unwrap();
    let mut step: u64 = 0;
    let mut ticks: u64 = 0;
    g.bench_function("control_tick_4d_obs39", |bench| {
        bench.iter_custom(|iters| {
            in_blocks(iters, |n| {
                sch.submit(&chunk, BLOCK, step as f64 / HZ).unwrap();
                let start = Instant::now();
                for i in 0..n as usize {
                    let (a, st) = tick.begin(&sch, black_box(step)).unwrap();
                    black_box((a[0], st));
                    let state = &observations[i * S..(i + 1) * S];
                    tick.log_step(
                        &log,
                        step,
                        step * PERIOD_NS,
                        state,
                        Some(false),
                        1e-5,
                        6e-4,
                        4e-5,
                    )
                    .unwrap();
                    step += 1;
                }
                let elapsed = start.elapsed();
                log.flush().unwrap(); // drain the writer outside the timed region
                ticks += n;
                elapsed
            })
        })
    });
    assert_eq!(
        tick.fresh(),
        tick.ticks(),
        "every measured tick must pop a fresh action"
    );
    log.close().unwrap();
    assert_eq!(log.stats().written, ticks * 3);
}

fn bench_tick(c: &mut Criterion) {
    let mut g = c.benchmark_group("tick");
    g.throughput(Throughput::Elements(1));
    tick_bench(&mut g, "pop_log_jerk_4d", None);
    tick_bench(&mut g, "pop_log_jerk_4d_obs39", Some(39));
    control_tick_bench(&mut g);
    g.finish();
}

fn config() -> Criterion {
    Criterion::default()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .sample_size(30)
}

criterion_group! {
    name = benches;
    config = config();
    targets = bench_fourier, bench_resample, bench_jerk, bench_scheduler, bench_logger, bench_tick
}
criterion_main!(benches);
