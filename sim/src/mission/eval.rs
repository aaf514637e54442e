//! `gta-sim eval`: many missions, in parallel workers, in shards, resumable, summarised.
//!
//! Each selected episode runs with [`super::run`] in its own folder `DIR/episodes/ID`; each
//! worker has its own ROS 2 domain ([`DOMAIN_BASE`] + worker index by default) and the children pick free
//! ports, so workers go side by side. Every finished episode appends one line to
//! `DIR/results.jsonl` (flushed as it finishes), a failed one (a child crashed, a setup error)
//! too, with the error text: one bad episode does not end the run. `--resume` skips the ids
//! already there; `--shard i/n` takes every n-th episode starting at i, so shards run as
//! independent jobs and `--merge` combines their `results.jsonl` files (de-duplicated by id).
//!
//! At the end `summary.json`, `summary.md` (the paper's columns NE↓ OSR↑ SR↑ SPL↑ nDTW↑ TL,
//! overall and by episode group) and `report.html` (each episode with its metrics and links to
//! its folder). Means are [`metrics::summarise`] over the scored episodes; failed episodes have
//! no metrics and are counted apart (`failed`), never averaged in.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

use gta_proto::clock::{Clock, duration_between};
use serde::{Deserialize, Serialize};

use super::{MissionConfig, MissionError};
use crate::episode::{EpisodeFile, EpisodeId};
use crate::metrics::{self, EpisodeMetrics, Summary};

/// The ROS 2 domain of worker 0; worker `w` uses `DOMAIN_BASE + w`.
pub const DOMAIN_BASE: u16 = 150;
/// The most workers (domains 150–199).
pub const MAX_WORKERS: usize = 50;
/// The results file in an eval folder.
pub const RESULTS: &str = "results.jsonl";

/// The shipped benchmark's episodes file.
const BENCHMARK_JSON: &str = include_str!("../../benchmark/gta_bench_v1.json");

/// Why an evaluation cannot run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Bad options.
    #[error("{0}")]
    Options(String),
    /// A file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: std::io::Error,
    },
    /// A file that does not parse.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The line (1-based; 0 for the whole file).
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Interrupted (Ctrl-C); what finished is in results.jsonl.
    #[error("interrupted; the finished episodes are in results.jsonl (continue with --resume)")]
    Interrupted,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> EvalError + '_ {
    move |source| EvalError::Io {
        path: path.to_owned(),
        source,
    }
}

/// An episode to run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EvalEpisode {
    /// The benchmark id (`seed · 100 + k`).
    pub id: u64,
    /// Its group (`info.gta.group`, "-" when the file has none).
    pub group: String,
}

/// The episodes of an R2R-CE episode file, in its order. `mission::run` runs benchmark episodes
/// (houses rebuilt from their seeds), so every id must be numeric.
pub fn episodes_of(file: &EpisodeFile) -> Result<Vec<EvalEpisode>, String> {
    file.episodes
        .iter()
        .map(|e| {
            let id = match &e.episode_id {
                EpisodeId::Number(n) => *n,
                EpisodeId::Text(t) => {
                    return Err(format!(
                        "episode {t:?}: gta-sim eval runs episodes with numeric ids"
                    ));
                }
            };
            let group = e
                .extra
                .get("info")
                .and_then(|i| i["gta"]["group"].as_str())
                .unwrap_or("-")
                .to_owned();
            Ok(EvalEpisode { id, group })
        })
        .collect()
}

/// The shipped benchmark's episodes.
pub fn benchmark_episodes() -> Vec<EvalEpisode> {
    let file: EpisodeFile =
        serde_json::from_str(BENCHMARK_JSON).expect("the shipped benchmark file parses");
    episodes_of(&file).expect("the shipped benchmark has numeric ids")
}

/// `--shard i/n`: every n-th episode starting at i (0 ≤ i < n).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// Which shard.
    pub index: usize,
    /// Of how many.
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("{s:?}: a shard is i/n, e.g. 0/4"))?;
        let index: usize = i.trim().parse().map_err(|e| format!("{s:?}: {e}"))?;
        let count: usize = n.trim().parse().map_err(|e| format!("{s:?}: {e}"))?;
        if count == 0 || index >= count {
            return Err(format!("{s:?}: a shard i/n needs 0 <= i < n"));
        }
        Ok(Self { index, count })
    }
}

/// The episodes to run: of `group` (all when `None`), of the shard, at most `max` of them.
pub fn select(
    episodes: &[EvalEpisode],
    group: Option<&str>,
    shard: Option<Shard>,
    max: Option<usize>,
) -> Vec<EvalEpisode> {
    let shard = shard.unwrap_or(Shard { index: 0, count: 1 });
    episodes
        .iter()
        .filter(|e| group.is_none_or(|g| e.group == g))
        .skip(shard.index)
        .step_by(shard.count)
        .take(max.unwrap_or(usize::MAX))
        .cloned()
        .collect()
}

/// One line of `results.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// The episode id.
    pub id: String,
    /// Its group.
    pub group: String,
    /// The episode's final status (`stopped`, `failed`, `aborted`, `limit_reached`), or
    /// `error` when the mission did not run to an end (see `error`).
    pub status: String,
    /// Why it ended, when the server said.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Why the mission failed (status `error`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Steps taken.
    #[serde(default)]
    pub steps: usize,
    /// The VLN-CE metrics (absent for status `error`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metrics: Option<EpisodeMetrics>,
    /// The episode folder, relative to the results file's folder.
    pub folder: String,
    /// Wall-clock seconds the mission took.
    #[serde(default)]
    pub wall_s: f64,
    /// Of them, the server's steps waiting for the model.
    #[serde(default)]
    pub brain_s: f64,
    /// Of them, the server's steps doing their own work (renders, prompt, decoding).
    #[serde(default)]
    pub overhead_s: f64,
}

/// Reads a results file; a missing file is empty, a torn last line (a killed run) is skipped.
pub fn read_results(path: &Path) -> Result<Vec<EpisodeResult>, EvalError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err(path)(e)),
    };
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(line) {
            Ok(r) => out.push(r),
            // the last line of a run that was killed while writing it
            Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => {}
            Err(e) => {
                return Err(EvalError::Parse {
                    path: path.to_owned(),
                    line: i + 1,
                    message: e.to_string(),
                });
            }
        }
    }
    Ok(out)
}

/// One result per id, the last one given winning, in order of first appearance.
pub fn dedup(results: Vec<EpisodeResult>) -> Vec<EpisodeResult> {
    let mut order: Vec<String> = Vec::new();
    let mut by_id: BTreeMap<String, EpisodeResult> = BTreeMap::new();
    for r in results {
        if !by_id.contains_key(&r.id) {
            order.push(r.id.clone());
        }
        by_id.insert(r.id.clone(), r);
    }
    order
        .into_iter()
        .filter_map(|id| by_id.remove(&id))
        .collect()
}

/// The results of several eval folders (shards), de-duplicated by id; each folder path is
/// made relative to `out` where it can be (else it stays as the shard folder joined with it).
pub fn merge(dirs: &[PathBuf]) -> Result<Vec<EpisodeResult>, EvalError> {
    let mut all = Vec::new();
    for dir in dirs {
        for mut r in read_results(&dir.join(RESULTS))? {
            r.folder = dir.join(&r.folder).to_string_lossy().into_owned();
            all.push(r);
        }
    }
    Ok(dedup(all))
}

/// The summary of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Episodes with a result.
    pub episodes: usize,
    /// Of them, scored (with metrics).
    pub scored: usize,
    /// Of them, failed to run (status `error`, no metrics).
    pub failed: usize,
    /// The ids of the failed ones.
    pub failed_ids: Vec<String>,
    /// Means over the scored episodes (`None` when none was scored).
    pub overall: Option<Summary>,
    /// Means by episode group.
    pub by_group: BTreeMap<String, Summary>,
    /// Median wall-clock seconds per episode (scored ones).
    pub median_wall_s: Option<f64>,
    /// The share of the scored episodes' wall time the server's steps spent on their own work
    /// (renders, prompt, decoding): the decision overhead.
    pub decision_overhead_share: Option<f64>,
    /// The share of it they spent waiting for the model.
    pub brain_share: Option<f64>,
}

/// Summarises results: [`metrics::summarise`] overall and per group over the scored ones.
pub fn summarise(results: &[EpisodeResult]) -> EvalSummary {
    let scored: Vec<&EpisodeResult> = results.iter().filter(|r| r.metrics.is_some()).collect();
    let metrics_of = |rs: &[&EpisodeResult]| -> Vec<EpisodeMetrics> {
        rs.iter().filter_map(|r| r.metrics.clone()).collect()
    };
    let groups: BTreeSet<&str> = scored.iter().map(|r| r.group.as_str()).collect();
    let by_group = groups
        .into_iter()
        .filter_map(|g| {
            let in_group: Vec<&EpisodeResult> =
                scored.iter().copied().filter(|r| r.group == g).collect();
            metrics::summarise(&metrics_of(&in_group)).map(|s| (g.to_owned(), s))
        })
        .collect();
    let mut walls: Vec<f64> = scored.iter().map(|r| r.wall_s).collect();
    walls.sort_by(f64::total_cmp);
    let median_wall_s = (!walls.is_empty()).then(|| {
        let n = walls.len();
        if n % 2 == 1 {
            walls[n / 2]
        } else {
            f64::midpoint(walls[n / 2 - 1], walls[n / 2])
        }
    });
    let wall: f64 = scored.iter().map(|r| r.wall_s).sum();
    let share = |f: fn(&EpisodeResult) -> f64| {
        (wall > 0.0).then(|| scored.iter().map(|r| f(r)).sum::<f64>() / wall)
    };
    let failed_ids: Vec<String> = results
        .iter()
        .filter(|r| r.metrics.is_none())
        .map(|r| r.id.clone())
        .collect();
    EvalSummary {
        episodes: results.len(),
        scored: scored.len(),
        failed: failed_ids.len(),
        failed_ids,
        overall: metrics::summarise(&metrics_of(&scored)),
        by_group,
        median_wall_s,
        decision_overhead_share: share(|r| r.overhead_s),
        brain_share: share(|r| r.brain_s),
    }
}

fn row(name: &str, s: &Summary) -> String {
    format!(
        "| {name} | {} | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} |\n",
        s.episodes,
        s.distance_to_goal,
        100.0 * s.oracle_success,
        100.0 * s.success,
        100.0 * s.spl,
        100.0 * s.ndtw,
        s.path_length,
    )
}

/// The paper's table: NE (m) ↓, OSR ↑, SR ↑, SPL ↑, nDTW ↑ (percent) and TL (m), overall and by
/// group.
pub fn summary_markdown(summary: &EvalSummary) -> String {
    let mut md = String::from(
        "| Episodes | N | NE↓ | OSR↑ | SR↑ | SPL↑ | nDTW↑ | TL |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    if let Some(s) = &summary.overall {
        md += &row("all", s);
    }
    for (g, s) in &summary.by_group {
        md += &row(g, s);
    }
    let _ = write!(
        md,
        "\nNE and TL in metres; OSR, SR, SPL and nDTW in percent. {} episodes, {} scored, {} \
         failed to run",
        summary.episodes, summary.scored, summary.failed
    );
    if summary.failed_ids.is_empty() {
        md.push_str(".\n");
    } else {
        let _ = writeln!(md, " ({}).", summary.failed_ids.join(", "));
    }
    if let Some(w) = summary.median_wall_s {
        let _ = writeln!(md, "Median wall time per episode: {w:.1} s.");
    }
    if let (Some(o), Some(b)) = (summary.decision_overhead_share, summary.brain_share) {
        let _ = writeln!(
            md,
            "Of the wall time, the server's decisions spent {:.1} % on their own work (renders, \
             prompt, decoding) and {:.1} % waiting for the model.",
            100.0 * o,
            100.0 * b
        );
    }
    md
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The trajectory picture of an episode folder, if it has one.
fn trajectory_picture(folder: &Path) -> Option<&'static str> {
    ["trajectory.png", "trajectory.svg"]
        .into_iter()
        .find(|f| folder.join(f).is_file())
}

/// An HTML page: the summary table, then every episode with its metrics and links to its
/// folder, its transcript and its trajectory picture. `base` is the folder the page is in
/// (episode folders are resolved against it to find pictures).
pub fn report_html(results: &[EpisodeResult], summary: &EvalSummary, base: &Path) -> String {
    let mut h = String::from(
        "<!doctype html><meta charset=utf-8><title>gta evaluation</title>\
         <style>body{font:14px sans-serif;margin:2em}table{border-collapse:collapse}\
         td,th{border:1px solid #ccc;padding:.2em .5em;text-align:right}\
         td.l{text-align:left}.err{color:#a00}img{max-width:16em}</style><h1>gta evaluation</h1>",
    );
    h.push_str("<table><tr><th>episodes<th>N<th>NE↓<th>OSR↑<th>SR↑<th>SPL↑<th>nDTW↑<th>TL</tr>");
    let srow = |h: &mut String, name: &str, s: &Summary| {
        let _ = write!(
            h,
            "<tr><td class=l>{}<td>{}<td>{:.2}<td>{:.1}<td>{:.1}<td>{:.1}<td>{:.1}<td>{:.2}</tr>",
            escape(name),
            s.episodes,
            s.distance_to_goal,
            100.0 * s.oracle_success,
            100.0 * s.success,
            100.0 * s.spl,
            100.0 * s.ndtw,
            s.path_length
        );
    };
    if let Some(s) = &summary.overall {
        srow(&mut h, "all", s);
    }
    for (g, s) in &summary.by_group {
        srow(&mut h, g, s);
    }
    let _ = write!(
        h,
        "</table><p>{} episodes, {} scored, {} failed to run.</p><h2>Episodes</h2>\
         <table><tr><th>id<th>group<th>status<th>steps<th>NE<th>SR<th>SPL<th>nDTW<th>TL\
         <th>wall s<th>links<th>trajectory</tr>",
        summary.episodes, summary.scored, summary.failed
    );
    for r in results {
        let folder = escape(&r.folder);
        let _ = write!(
            h,
            "<tr><td class=l>{}<td class=l>{}<td class=l>{}<td>{}",
            escape(&r.id),
            escape(&r.group),
            escape(&r.status),
            r.steps
        );
        match &r.metrics {
            Some(m) => {
                let _ = write!(
                    h,
                    "<td>{:.2}<td>{}<td>{:.2}<td>{:.2}<td>{:.2}",
                    m.distance_to_goal, m.success, m.spl, m.ndtw, m.path_length
                );
            }
            None => {
                let _ = write!(
                    h,
                    "<td colspan=5 class='l err'>{}",
                    escape(r.error.as_deref().unwrap_or("not scored"))
                );
            }
        }
        let _ = write!(
            h,
            "<td>{:.0}<td class=l><a href=\"{folder}/\">folder</a> · \
             <a href=\"{folder}/transcript.html\">transcript</a><td>",
            r.wall_s
        );
        if let Some(pic) = trajectory_picture(&base.join(&r.folder)) {
            let _ = write!(
                h,
                "<a href=\"{folder}/{pic}\"><img src=\"{folder}/{pic}\" alt=trajectory></a>"
            );
        }
        h.push_str("</tr>");
    }
    h.push_str("</table>");
    h
}

/// Writes `summary.json`, `summary.md` and `report.html` of `results` into `dir`.
pub fn write_summaries(dir: &Path, results: &[EpisodeResult]) -> Result<EvalSummary, EvalError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let summary = summarise(results);
    let put = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(io_err(&p))
    };
    put(
        "summary.json",
        &serde_json::to_string_pretty(&summary).unwrap_or_default(),
    )?;
    put("summary.md", &summary_markdown(&summary))?;
    put("report.html", &report_html(results, &summary, dir))?;
    Ok(summary)
}

/// The progress line: done/total, SR so far, ETA from the mean time per finished episode.
pub fn progress_line(
    done: usize,
    total: usize,
    successes: f64,
    scored: usize,
    elapsed: Duration,
) -> String {
    const WIDTH: usize = 30;
    let filled = (done * WIDTH).checked_div(total).unwrap_or(WIDTH);
    let bar: String = "#".repeat(filled) + &"-".repeat(WIDTH - filled);
    let sr = if scored > 0 {
        format!("{:.0}%", 100.0 * successes / scored as f64)
    } else {
        "-".to_owned()
    };
    // the parallel workers are in the throughput: elapsed time per finished episode
    let eta = if done >= total {
        "done".to_owned()
    } else if done > 0 {
        format_secs(elapsed.as_secs_f64() / done as f64 * (total - done) as f64)
    } else {
        "?".to_owned()
    };
    format!("[{bar}] {done}/{total} SR {sr} ETA {eta}")
}

fn format_secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else {
        format!("{}m{:02}s", s / 60, s % 60)
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Every episode's mission, less its id, folder and ROS 2 domain.
    pub mission: MissionConfig,
    /// The eval folder.
    pub out_dir: PathBuf,
    /// Parallel workers (1..=[`MAX_WORKERS`]).
    pub workers: usize,
    /// The ROS 2 domain of worker 0 ([`DOMAIN_BASE`] by default); worker `w` gets base + w,
    /// all within 0..=232.
    pub ros_domain_base: u16,
    /// Skip the ids already in results.jsonl (else an existing non-empty one is an error).
    pub resume: bool,
}

/// What the workers share.
struct Shared {
    todo: VecDeque<EvalEpisode>,
    file: std::fs::File,
    new: Vec<EpisodeResult>,
    successes: f64,
    scored: usize,
    write_error: Option<EvalError>,
}

/// Runs `episodes` and returns every result in results.jsonl (old ones with `resume`) with
/// their summary, written to the folder. `progress` gets the progress line (no newline) after
/// each episode; `interrupted` is polled (Ctrl-C).
pub fn run_eval(
    config: &EvalConfig,
    episodes: &[EvalEpisode],
    clock: &dyn Clock,
    progress: &(dyn Fn(&str) + Sync),
    interrupted: &(dyn Fn() -> bool + Sync),
) -> Result<(Vec<EpisodeResult>, EvalSummary), EvalError> {
    if config.workers == 0 || config.workers > MAX_WORKERS {
        return Err(EvalError::Options(format!(
            "--workers must be 1..={MAX_WORKERS} (each worker has its own ROS 2 domain)"
        )));
    }
    if usize::from(config.ros_domain_base) + config.workers - 1 > 232 {
        return Err(EvalError::Options(format!(
            "ROS 2 domains {}..{} of {} workers go past 232",
            config.ros_domain_base,
            usize::from(config.ros_domain_base) + config.workers,
            config.workers
        )));
    }
    let out = &config.out_dir;
    std::fs::create_dir_all(out.join("episodes")).map_err(io_err(out))?;
    let results_path = out.join(RESULTS);
    let earlier = read_results(&results_path)?;
    if !earlier.is_empty() && !config.resume {
        return Err(EvalError::Options(format!(
            "{} already has {} results: pass --resume to continue, or another --out",
            results_path.display(),
            earlier.len()
        )));
    }
    let done_ids: BTreeSet<String> = earlier.iter().map(|r| r.id.clone()).collect();
    let todo: VecDeque<EvalEpisode> = episodes
        .iter()
        .filter(|e| !done_ids.contains(&e.id.to_string()))
        .cloned()
        .collect();
    let total = todo.len();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&results_path)
        .map_err(io_err(&results_path))?;
    let shared = Mutex::new(Shared {
        todo,
        file,
        new: Vec::new(),
        successes: 0.0,
        scored: 0,
        write_error: None,
    });
    let start = clock.now();
    let workers = config.workers.min(total.max(1));
    progress(&progress_line(0, total, 0.0, 0, Duration::ZERO));
    std::thread::scope(|scope| {
        for w in 0..workers {
            let (shared, results_path) = (&shared, &results_path);
            scope.spawn(move || {
                loop {
                    if interrupted() {
                        return;
                    }
                    let Some(episode) = shared.lock().ok().and_then(|mut s| s.todo.pop_front())
                    else {
                        return;
                    };
                    let Some(result) = run_one(config, &episode, w, clock, interrupted) else {
                        return; // interrupted: not recorded, --resume runs it again
                    };
                    let Ok(mut s) = shared.lock() else { return };
                    let line = serde_json::to_string(&result).unwrap_or_default() + "\n";
                    if let Err(e) = s
                        .file
                        .write_all(line.as_bytes())
                        .and_then(|()| s.file.flush())
                    {
                        s.write_error = Some(io_err(results_path)(e));
                        s.todo.clear();
                        return;
                    }
                    if let Some(m) = &result.metrics {
                        s.successes += m.success;
                        s.scored += 1;
                    }
                    s.new.push(result);
                    progress(&progress_line(
                        s.new.len(),
                        total,
                        s.successes,
                        s.scored,
                        duration_between(start, clock.now()),
                    ));
                }
            });
        }
    });
    let shared = shared
        .into_inner()
        .map_err(|_| EvalError::Options("a worker panicked".into()))?;
    if let Some(e) = shared.write_error {
        return Err(e);
    }
    if interrupted() {
        return Err(EvalError::Interrupted);
    }
    let results = dedup(earlier.into_iter().chain(shared.new).collect());
    let summary = write_summaries(out, &results)?;
    Ok((results, summary))
}

/// Runs one episode; `None` when interrupted.
fn run_one(
    config: &EvalConfig,
    episode: &EvalEpisode,
    worker: usize,
    clock: &dyn Clock,
    interrupted: &dyn Fn() -> bool,
) -> Option<EpisodeResult> {
    let folder = format!("episodes/{}", episode.id);
    let mut mission = config.mission.clone();
    mission.episode_id = episode.id;
    mission.out_dir = config.out_dir.join(&folder);
    mission.ros_domain = config.ros_domain_base + u16::try_from(worker).unwrap_or(0);
    let began = clock.now();
    // The steps go to the episode's own progress log, not the shared terminal.
    let log_path = mission.out_dir.join("progress.log");
    let _ = std::fs::create_dir_all(&mission.out_dir);
    let mut log = std::fs::File::create(&log_path).ok();
    let mut note = |p: super::Progress| {
        if let Some(f) = log.as_mut() {
            let _ = writeln!(f, "{p:?}");
        }
    };
    let outcome = super::run(&mission, &mut note, interrupted);
    let wall_s = duration_between(began, clock.now()).as_secs_f64();
    let base = EpisodeResult {
        id: episode.id.to_string(),
        group: episode.group.clone(),
        status: "error".into(),
        reason: None,
        error: None,
        steps: 0,
        metrics: None,
        folder,
        wall_s,
        brain_s: 0.0,
        overhead_s: 0.0,
    };
    match outcome {
        Ok(r) => Some(EpisodeResult {
            status: r.status,
            reason: r.reason,
            steps: r.steps,
            metrics: Some(r.metrics),
            brain_s: r.brain_s,
            overhead_s: r.overhead_s,
            ..base
        }),
        Err(MissionError::Interrupted) => None,
        Err(e) => Some(EpisodeResult {
            error: Some(e.to_string()),
            ..base
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics(ne: f64, success: f64, spl: f64, ndtw: f64, tl: f64) -> EpisodeMetrics {
        EpisodeMetrics {
            distance_to_goal: ne,
            success,
            oracle_success: success.max(if ne < 5.0 { 1.0 } else { 0.0 }),
            spl,
            path_length: tl,
            steps_taken: 10,
            ndtw,
            ndtw_fastdtw: ndtw,
            sdtw: success * ndtw,
            sdtw_fastdtw: success * ndtw,
            start_distance_to_goal: 7.0,
        }
    }

    fn result(id: u64, group: &str, m: Option<EpisodeMetrics>) -> EpisodeResult {
        EpisodeResult {
            id: id.to_string(),
            group: group.into(),
            status: if m.is_some() { "stopped" } else { "error" }.into(),
            reason: None,
            error: m.is_none().then(|| "gta-onboard exited 1".to_owned()),
            steps: 3,
            metrics: m,
            folder: format!("episodes/{id}"),
            wall_s: id as f64,
            brain_s: 1.0,
            overhead_s: 2.0,
        }
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gta-eval-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn shards_partition_the_selection_and_keep_its_order() {
        let all = benchmark_episodes();
        assert_eq!(all.len(), 100);
        assert_eq!(all[0].id, 100);
        let mut union: Vec<u64> = Vec::new();
        for i in 0..3 {
            let shard = select(&all, None, Some(Shard { index: i, count: 3 }), None);
            assert!(
                shard
                    .iter()
                    .enumerate()
                    .all(|(k, e)| e.id == all[i + 3 * k].id)
            );
            union.extend(shard.iter().map(|e| e.id));
        }
        union.sort_unstable();
        let mut ids: Vec<u64> = all.iter().map(|e| e.id).collect();
        ids.sort_unstable();
        assert_eq!(union, ids);
        // group first, then shard, then the cap
        let long = select(&all, Some("long-horizon"), None, None);
        assert!(!long.is_empty() && long.iter().all(|e| e.group == "long-horizon"));
        let capped = select(
            &all,
            Some("long-horizon"),
            Some(Shard { index: 1, count: 2 }),
            Some(2),
        );
        assert_eq!(capped, vec![long[1].clone(), long[3].clone()]);
        assert_eq!("1/4".parse::<Shard>(), Ok(Shard { index: 1, count: 4 }));
        for bad in ["4/4", "1", "a/2", "0/0"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn results_round_trip_and_a_torn_last_line_is_skipped() {
        let dir = temp("torn");
        let path = dir.join(RESULTS);
        let a = result(100, "single-room", Some(metrics(1.0, 1.0, 0.9, 0.8, 7.5)));
        let b = result(101, "multi-room", None);
        let text = format!(
            "{}\n{}\n{{\"id\":\"102\",\"gro",
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&b).unwrap()
        );
        std::fs::write(&path, text).unwrap();
        assert_eq!(read_results(&path).unwrap(), vec![a.clone(), b.clone()]);
        // a bad line in the middle is an error, with its number
        std::fs::write(
            &path,
            format!("x\n{}\n", serde_json::to_string(&a).unwrap()),
        )
        .unwrap();
        assert!(matches!(
            read_results(&path),
            Err(EvalError::Parse { line: 1, .. })
        ));
        assert!(read_results(&dir.join("none.jsonl")).unwrap().is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn merge_deduplicates_by_id_keeping_the_last_shard_given() {
        let (d0, d1) = (temp("merge0"), temp("merge1"));
        let write = |d: &Path, rs: &[EpisodeResult]| {
            let text: String = rs
                .iter()
                .map(|r| serde_json::to_string(r).unwrap() + "\n")
                .collect();
            std::fs::write(d.join(RESULTS), text).unwrap();
        };
        let failed = result(101, "multi-room", None);
        let rerun = result(101, "multi-room", Some(metrics(0.5, 1.0, 1.0, 1.0, 5.0)));
        write(&d0, &[result(100, "single-room", None), failed]);
        write(&d1, &[rerun.clone(), result(102, "long-horizon", None)]);
        let merged = merge(&[d0.clone(), d1.clone()]).unwrap();
        let ids: Vec<&str> = merged.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(ids, ["100", "101", "102"]);
        assert_eq!(merged[1].metrics, rerun.metrics);
        // folders point into the shard they came from
        assert_eq!(
            merged[1].folder,
            d1.join("episodes/101").to_string_lossy().as_ref()
        );
        let summary = summarise(&merged);
        assert_eq!(
            (summary.episodes, summary.scored, summary.failed),
            (3, 1, 2)
        );
        assert_eq!(summary.failed_ids, ["100", "102"]);
        for d in [d0, d1] {
            std::fs::remove_dir_all(d).unwrap();
        }
    }

    #[test]
    fn summaries_by_group_are_metrics_summarise_of_the_group() {
        let a = metrics(1.0, 1.0, 0.9, 0.8, 7.5);
        let b = metrics(4.0, 0.0, 0.0, 0.3, 12.0);
        let c = metrics(2.0, 1.0, 0.7, 0.6, 9.0);
        let results = vec![
            result(100, "long-horizon", Some(a.clone())),
            result(101, "single-room", Some(b.clone())),
            result(102, "long-horizon", Some(c.clone())),
            result(103, "single-room", None),
        ];
        let s = summarise(&results);
        assert_eq!(
            s.overall,
            metrics::summarise(&[a.clone(), b.clone(), c.clone()])
        );
        assert_eq!(
            s.by_group.get("long-horizon"),
            metrics::summarise(&[a, c]).as_ref()
        );
        assert_eq!(
            s.by_group.get("single-room"),
            metrics::summarise(&[b]).as_ref()
        );
        assert_eq!(s.by_group.len(), 2);
        assert_eq!((s.scored, s.failed), (3, 1));
        assert_eq!(s.median_wall_s, Some(101.0));
        // Over the three scored (100 + 101 + 102 s of wall time): 3 × 2 s own work, 3 × 1 s model.
        assert!((s.decision_overhead_share.unwrap() - 6.0 / 303.0).abs() < 1e-12);
        assert!((s.brain_share.unwrap() - 3.0 / 303.0).abs() < 1e-12);
        let overall = s.overall.as_ref().unwrap();
        assert!((overall.success - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn the_markdown_table_has_the_papers_columns_overall_and_by_group() {
        let results = vec![
            result(100, "long-horizon", Some(metrics(1.0, 1.0, 0.9, 0.8, 7.5))),
            result(101, "single-room", Some(metrics(4.0, 0.0, 0.0, 0.3, 12.0))),
            result(102, "single-room", None),
        ];
        let md = summary_markdown(&summarise(&results));
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(
            lines[0],
            "| Episodes | N | NE↓ | OSR↑ | SR↑ | SPL↑ | nDTW↑ | TL |"
        );
        assert_eq!(
            lines[2],
            "| all | 2 | 2.50 | 100.0 | 50.0 | 45.0 | 55.0 | 9.75 |"
        );
        assert_eq!(
            lines[3],
            "| long-horizon | 1 | 1.00 | 100.0 | 100.0 | 90.0 | 80.0 | 7.50 |"
        );
        assert_eq!(
            lines[4],
            "| single-room | 1 | 4.00 | 100.0 | 0.0 | 0.0 | 30.0 | 12.00 |"
        );
        assert!(md.contains("3 episodes, 2 scored, 1 failed to run (102)."));
    }

    #[test]
    fn the_report_links_each_episode_and_its_picture_when_there_is_one() {
        let dir = temp("report");
        std::fs::create_dir_all(dir.join("episodes/100")).unwrap();
        std::fs::write(dir.join("episodes/100/trajectory.png"), b"png").unwrap();
        let results = vec![
            result(100, "long-horizon", Some(metrics(1.0, 1.0, 0.9, 0.8, 7.5))),
            result(101, "single-room", None),
        ];
        let html = report_html(&results, &summarise(&results), &dir);
        assert!(html.contains("<a href=\"episodes/100/transcript.html\">"));
        assert!(html.contains("<img src=\"episodes/100/trajectory.png\""));
        assert!(!html.contains("episodes/101/trajectory"));
        assert!(html.contains("gta-onboard exited 1"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_progress_line_shows_done_sr_and_eta() {
        assert_eq!(
            progress_line(0, 4, 0.0, 0, Duration::ZERO),
            "[------------------------------] 0/4 SR - ETA ?"
        );
        assert_eq!(
            progress_line(1, 4, 1.0, 1, Duration::from_secs(100)),
            "[#######-----------------------] 1/4 SR 100% ETA 5m00s"
        );
        assert!(progress_line(4, 4, 3.0, 4, Duration::from_secs(9)).ends_with("SR 75% ETA done"));
    }
}
