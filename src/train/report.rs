//! What training tells as it goes and leaves behind: progress lines, the epochs' log, the
//! loss curves and validation figures.

use super::*;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct EpochLog {
    pub(super) epoch: usize,
    pub(super) lr: f64,
    pub(super) train: Losses,
    pub(super) val: Losses,
    /// Share of validation tuples whose positive beats every negative by the matching similarity.
    pub(super) val_tuple_accuracy: f64,
    /// mAP of the held-out place photos among themselves, and of the held-out GPS photos.
    pub(super) val_map_places: f64,
    pub(super) val_map_gps: f64,
    pub(super) val_recall1_places: f64,
    /// MMA@3 of the student on the held-out photos' warped copies.
    pub(super) val_warp_mma: f64,
    pub(super) seconds: f64,
}

impl EpochLog {
    /// What picks the pyramid's epoch: both held-out sets' mAP alike.
    pub(super) fn global_score(&self) -> f64 {
        (self.val_map_places + self.val_map_gps) / 2.0
    }
}

/// Progress on one line of stderr; to a log file (not a terminal) only every tenth.
pub(super) fn progress(what: &str, done: usize, total: usize, extra: &str, started: Instant) {
    use std::io::IsTerminal;
    let terminal = std::io::stderr().is_terminal();
    if !terminal && done != total && !done.is_multiple_of(total.div_ceil(10).max(1)) {
        return;
    }
    let width = 30;
    let filled = done * width / total.max(1);
    let elapsed = started.elapsed().as_secs_f64();
    let eta = if done > 0 { elapsed / done as f64 * (total - done) as f64 } else { 0.0 };
    let line = format!(
        "{what} [{}{}] {done}/{total} {extra} ({elapsed:.0} s, {eta:.0} s left)",
        "=".repeat(filled),
        " ".repeat(width - filled)
    );
    match (terminal, done == total) {
        (true, false) => eprint!("\r{line}   "),
        (true, true) => eprintln!("\r{line}   "),
        (false, _) => eprintln!("{line}"),
    }
}

pub(super) fn relative(path: &Path, root: &Path) -> String {
    path.strip_prefix(root).unwrap_or(path).display().to_string()
}

pub(super) fn write_logs(dir: &Path, history: &[EpochLog], baseline: &Baseline) -> Result<()> {
    let mut csv = String::from(
        "epoch,lr,train_loss,train_matching,train_contrastive,train_distillation,val_loss,val_matching,\
         val_contrastive,val_distillation,val_tuple_accuracy,teacher_tuple_accuracy,val_map_places,gem_map_places,\
         val_map_gps,gem_map_gps,val_recall1_places,val_warp_mma3,teacher_warp_mma3,seconds\n",
    );
    for l in history {
        csv.push_str(&format!(
            "{},{:.6},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.1}\n",
            l.epoch,
            l.lr,
            l.train.total,
            l.train.matching,
            l.train.contrastive,
            l.train.distillation,
            l.val.total,
            l.val.matching,
            l.val.contrastive,
            l.val.distillation,
            l.val_tuple_accuracy,
            baseline.teacher_tuple_accuracy,
            l.val_map_places,
            baseline.gem_places,
            l.val_map_gps,
            baseline.gem_gps,
            l.val_recall1_places,
            l.val_warp_mma,
            baseline.teacher_warp_mma,
            l.seconds
        ));
    }
    let path = dir.join("training.csv");
    std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
    let series = |name: &'static str, f: &dyn Fn(&EpochLog) -> f64| (name, history.iter().map(f).collect::<Vec<_>>());
    let losses = [
        series("train matching", &|l| l.train.matching),
        series("val matching", &|l| l.val.matching),
        series("train contrastive", &|l| l.train.contrastive),
        series("val contrastive", &|l| l.val.contrastive),
        series("val distill x10", &|l| l.val.distillation * 10.0),
    ];
    let figures = [
        series("map places", &|l| l.val_map_places),
        series("gem places", &|_| baseline.gem_places),
        series("map gps", &|l| l.val_map_gps),
        series("gem gps", &|_| baseline.gem_gps),
        series("warped mma3", &|l| l.val_warp_mma),
        series("teacher mma3", &|_| baseline.teacher_warp_mma),
    ];
    let img = plot::chart(&[("losses by epoch", &losses[..]), ("validation by epoch", &figures[..])]);
    let path = dir.join("training.png");
    img.save(&path).map_err(|e| Error::write(&path, std::io::Error::other(e)))
}
