//! Memory over a long run, in one process: `--extractions` extractions (default 1000) of the
//! UKBench-56 photos in turn, then `--matches` matches (default 500) among 8 of them.
//! Prints resident memory after a warm-up and at the end (the growth must stay under 5%), and
//! the peak. `cargo bench --bench soak -- [--extractions N] [--matches N] [options]`.

#[path = "common.rs"]
mod common;

/// Resident set size now, from /proc (Linux).
fn resident_mb() -> f64 {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap_or_default();
    let pages: f64 = statm.split_whitespace().nth(1).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    pages * 4096.0 / 1e6
}

fn peak_mb() -> f64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage fills the struct it is given.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr()) };
    // SAFETY: zeroed, then filled by getrusage: every field is initialised.
    unsafe { usage.assume_init() }.ru_maxrss as f64 * 1024.0 / 1e6
}

fn main() {
    let (config, rest) = common::config(&common::args());
    let extractions: usize = common::value(&rest, "--extractions").unwrap_or(1000);
    let matches: usize = common::value(&rest, "--matches").unwrap_or(500);
    let (model, adapter) = common::model(config);
    let photos: Vec<image::RgbImage> =
        common::ukbench().iter().map(|(p, _)| ur2kid::image::open(p).unwrap_or_else(|e| panic!("{e}"))).collect();
    println!("soak: {adapter}; {}; {} photos", model.config().summary(), photos.len());
    // The features the matches use, dense maps and all, are made first and kept throughout.
    let kept: Vec<_> =
        photos.iter().step_by(7).map(|p| pollster::block_on(model.extract(p)).expect("extract")).collect();
    let warm_up = photos.len().min(extractions);
    let started = std::time::Instant::now();
    let mut after_warm_up = 0.0;
    for i in 0..extractions {
        pollster::block_on(model.extract(&photos[i % photos.len()])).expect("extract");
        if i + 1 == warm_up {
            after_warm_up = resident_mb();
            println!("after {warm_up} extractions (warm-up): resident {after_warm_up:.0} MB");
        } else if (i + 1) % 250 == 0 {
            println!("after {} extractions: resident {:.0} MB", i + 1, resident_mb());
        }
    }
    let extracted = resident_mb();
    for i in 0..matches {
        let (a, b) = (&kept[i % kept.len()], &kept[(i + 1) % kept.len()]);
        pollster::block_on(model.match_features(a, b)).expect("match");
    }
    let end = resident_mb();
    println!(
        "after {extractions} extractions: resident {extracted:.0} MB; after {matches} matches: {end:.0} MB; \
         growth since the warm-up {:+.1}%; peak {:.0} MB; {:.0} s",
        (end / after_warm_up - 1.0) * 100.0,
        peak_mb(),
        started.elapsed().as_secs_f64()
    );
}
