//! `urvc correct`, `urvc stats`, `urvc scaling`: the batch commands over a JSON Lines corpus,
//! and the engine flags they share.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use urvc::correct::scaling::scaling_study;
use urvc::correct::{CorrectError, RunOptions};
use urvc::index::{correct_corpus, Engine, EngineKind};
use urvc::model::{Episode, Params};

use super::io::{load, write_lines};
use super::BadInput;

/// Correct a corpus and write per-episode labels as JSON Lines.
#[derive(Args)]
pub struct CorrectArgs {
    #[command(flatten)]
    pub io: InputArg,
    /// Where to write the labels (JSON Lines, one episode per line; `-` for stdout).
    #[arg(long, short)]
    pub output: PathBuf,
    #[command(flatten)]
    pub engine: EngineArgs,
}

/// Print the stats of each task (JSON, one object per task per line).
#[derive(Args)]
pub struct StatsArgs {
    #[command(flatten)]
    pub io: InputArg,
    #[command(flatten)]
    pub engine: EngineArgs,
    /// Only this task.
    #[arg(long)]
    pub task: Option<String>,
    /// Indent the JSON.
    #[arg(long)]
    pub pretty: bool,
    /// Draw, per task, the two pictures behind the verdict into DIR/<task>.svg: the
    /// similarity distribution against ρ and the matched-g spread against the uniform band.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
}

/// The scaling study: coverage and roughness over seeded random subsets of each size (the
/// rows as one JSON line on stdout, as a table on stderr).
#[derive(Args)]
pub struct ScalingArgs {
    #[command(flatten)]
    pub io: InputArg,
    /// Subset sizes (episodes), comma-separated; sizes above a task's count are skipped.
    #[arg(long, value_delimiter = ',', default_value = "25,50,100")]
    pub sizes: Vec<usize>,
    /// Random subsets per size.
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Seed of the subset draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Draw the study into this SVG file: coverage and roughness against corpus size, mean
    /// ± std per task (the paper's Fig. 3).
    #[arg(long, value_name = "FILE.svg")]
    pub plot: Option<PathBuf>,
    #[command(flatten)]
    pub engine: EngineArgs,
}

#[derive(Args)]
pub struct InputArg {
    /// Episodes as JSON Lines (`-` for stdin).
    #[arg(long, short)]
    pub input: PathBuf,
}

#[derive(Args)]
pub struct EngineArgs {
    /// Band τ: candidates lie within this distance in normalized time.
    #[arg(long, default_value_t = Params::default().tau)]
    tau: f64,
    /// Threshold ρ: a representative counts only if its cosine similarity is at least this.
    #[arg(long, default_value_t = Params::default().rho)]
    rho: f64,
    /// Cap m: use at most the m most similar matches per frame [default: uncapped; 24 with
    /// --engine hnsw].
    #[arg(long)]
    top_m: Option<usize>,
    /// Horizon fraction h: the advantage looks max(1, round(h·n)) frames ahead.
    #[arg(long, default_value_t = Params::default().horizon)]
    horizon: f64,
    /// Share q of a task's frames labelled `advantage: positive`.
    #[arg(long, default_value_t = Params::default().positive_frac)]
    positive_frac: f64,
    /// Matching engine.
    #[arg(long, value_enum, default_value_t = EngineKind::Exact)]
    engine: EngineKind,
    /// Worker threads for the similarity products [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
    /// How the embeddings are held: f32 as given, or rounded to f16 (half the memory; as
    /// `engine.vectors` of `urvc serve`, whose labels this then reproduces).
    #[arg(long, default_value = "f32")]
    vectors: urvc::vectors::Precision,
    /// hnsw: frames sampled to fit the graphs' projection; a task is matched exactly until it
    /// holds this many frames (as `urvc serve` with `engine.kind = "hnsw"`).
    #[arg(long, default_value_t = urvc::index::IndexParams::default().fit_frames, help_heading = "hnsw engine")]
    index_fit_frames: usize,
    /// hnsw: candidate episodes each query frame nominates (at least m).
    #[arg(long, default_value_t = urvc::index::IndexParams::default().episodes_per_query, help_heading = "hnsw engine")]
    index_episodes_per_query: usize,
    /// hnsw: normalised time around the nominating query frames a nominated episode is
    /// matched on (1 = all frames; as `engine.index.match_radius`).
    #[arg(long, default_value_t = urvc::index::IndexParams::default().match_radius, help_heading = "hnsw engine")]
    index_match_radius: f64,
    /// Beyond the paper: ρ becomes this quantile of the task's per-(frame, episode) best
    /// in-band similarities [default: off, ρ as given].
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    rho_quantile: Option<f64>,
    /// Beyond the paper: keep only episodes whose match is within δ of the frame's best match.
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    delta: Option<f64>,
    /// Beyond the paper: similarity-weighted mean, weights exp((s − s_max)/T) [default: plain mean].
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    temperature: Option<f64>,
    /// Beyond the paper: subtract the task's mean embedding before similarity.
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    center: bool,
    /// Beyond the paper: whiten the task's embeddings (centre, unit variance per principal axis).
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    whiten: bool,
}

impl EngineArgs {
    fn params(&self) -> Result<Params> {
        let p = Params {
            tau: self.tau,
            rho: self.rho,
            top_m: self.top_m,
            horizon: self.horizon,
            positive_frac: self.positive_frac,
            refine: urvc::model::Refine {
                rho_quantile: self.rho_quantile,
                delta: self.delta,
                temperature: self.temperature,
                center: self.center,
                whiten: self.whiten,
            },
        };
        let mut p = p;
        match self.engine {
            EngineKind::Exact => {}
            EngineKind::Hnsw => {
                p.top_m = Some(p.top_m.unwrap_or(urvc::index::DEFAULT_HNSW_TOP_M));
            }
            EngineKind::Auto => {
                return Err(BadInput(
                    "--engine auto is for `urvc serve` (it switches as the corpus grows); use exact or hnsw here".into(),
                )
                .into())
            }
        }
        p.validate().map_err(BadInput)?;
        Ok(p)
    }

    fn engine(&self) -> Engine {
        let index = urvc::index::IndexParams {
            fit_frames: self.index_fit_frames,
            episodes_per_query: self.index_episodes_per_query,
            match_radius: self.index_match_radius,
            ..urvc::index::IndexParams::default()
        };
        match self.engine {
            // `params` refuses auto; exact it would be.
            EngineKind::Exact | EngineKind::Auto => Engine::Exact,
            EngineKind::Hnsw => EngineKind::Hnsw.engine(index, index.fit_frames),
        }
    }

    fn threads(&self) -> usize {
        self.threads.unwrap_or_else(|| {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        })
    }
}

pub fn correct(a: CorrectArgs) -> Result<()> {
    let CorrectArgs { io, output, engine } = a;
    let params = engine.params()?;
    let episodes = load(&io.input, engine.vectors)?;
    let res = run_correction(
        &episodes,
        &params,
        false,
        true,
        engine.threads(),
        engine.engine(),
    )?;
    // Labels of a corpus whose embeddings do not follow progress are worse than time: say so
    // before anyone trains on them.
    print_verdicts(&res);
    write_lines(&output, |w| {
        for l in res.labels_in_input_order(&episodes) {
            serde_json::to_writer(&mut *w, l)?;
            w.write_all(b"\n")?;
        }
        Ok(())
    })
}

pub fn stats(a: StatsArgs) -> Result<()> {
    let StatsArgs {
        io,
        engine,
        task,
        pretty,
        plot,
    } = a;
    if let Some(dir) = &plot {
        std::fs::create_dir_all(dir)
            .map_err(|e| BadInput(format!("--plot {}: cannot create it: {e}", dir.display())))?;
    }
    let params = engine.params()?;
    let mut episodes = load(&io.input, engine.vectors)?;
    if let Some(t) = &task {
        episodes.retain(|e| &e.task == t);
        if episodes.is_empty() {
            return Err(BadInput(format!("no episode of task {t:?} in the input")).into());
        }
    }
    let res = run_correction(
        &episodes,
        &params,
        true,
        true,
        engine.threads(),
        engine.engine(),
    )?;
    print_verdicts(&res);
    if let Some(dir) = &plot {
        for t in &res.tasks {
            if let Some(d) = &t.stats.diagnostics {
                let path = dir.join(format!("{}.svg", super::plot::file_stem(&t.task)));
                super::plot::verdict(&path, &t.task, d)?;
                eprintln!(
                    "urvc: task {:?}: drew its verdict's pictures into {}",
                    t.task,
                    path.display()
                );
            }
        }
    }
    let engine_name = engine.engine().name();
    write_lines(Path::new("-"), |w| {
        for t in &res.tasks {
            // SPEC's stats, and the engine that computed them, as the service reports it.
            let stats = urvc::corpus::ServiceStats {
                engine: Some(engine_name.to_string()),
                ..urvc::corpus::ServiceStats::of(t.stats.clone())
            };
            if pretty {
                serde_json::to_writer_pretty(&mut *w, &stats)?;
            } else {
                serde_json::to_writer(&mut *w, &stats)?;
            }
            w.write_all(b"\n")?;
        }
        Ok(())
    })
}

pub fn scaling(a: ScalingArgs) -> Result<()> {
    let ScalingArgs {
        io,
        sizes,
        repeats,
        seed,
        plot,
        engine,
    } = a;
    if let Some(p) = &plot {
        check_svg_path(p)?;
    }
    let params = engine.params()?;
    let episodes = load(&io.input, engine.vectors)?;
    let mut tasks: Vec<&str> = Vec::new();
    for e in &episodes {
        if !tasks.contains(&e.task.as_str()) {
            tasks.push(&e.task);
        }
    }
    let mut rows = Vec::new();
    for t in tasks {
        let eps: Vec<&Episode> = episodes.iter().filter(|e| e.task == t).collect();
        rows.extend(scaling_study(
            t,
            &eps,
            &sizes,
            repeats,
            seed,
            &params,
            engine.threads(),
        ));
    }
    if rows.is_empty() {
        return Err(BadInput(format!(
            "no --sizes value fits: the input has {} episodes",
            episodes.len()
        ))
        .into());
    }
    // The table for people on stderr, the JSON for programs on stdout, as the other
    // commands do.
    {
        let mut w = std::io::stderr().lock();
        {
            writeln!(
                w,
                "{:<16} {:>6} {:>7} {:>22} {:>22} {:>22}",
                "task",
                "size",
                "repeats",
                format!("coverage_band@{}", rows[0].coverage_at),
                format!("coverage_any@{}", rows[0].coverage_at),
                "roughness"
            )?;
            for r in &rows {
                writeln!(
                    w,
                    "{:<16} {:>6} {:>7} {:>13.4} ± {:<6.4} {:>13.4} ± {:<6.4} {:>13.5} ± {:<6.5}",
                    r.task,
                    r.size,
                    r.repeats,
                    r.coverage_band_mean,
                    r.coverage_band_std,
                    r.coverage_any_mean,
                    r.coverage_any_std,
                    r.roughness_mean,
                    r.roughness_std
                )?;
            }
        }
    }
    if let Some(p) = &plot {
        super::plot::scaling(p, &rows)?;
        eprintln!("urvc: drew the study into {}", p.display());
    }
    write_lines(Path::new("-"), |w| {
        serde_json::to_writer(&mut *w, &rows)?;
        w.write_all(b"\n")?;
        Ok(())
    })
}

/// Refuses a plot path that is not `.svg` before any work is done.
fn check_svg_path(p: &Path) -> Result<()> {
    if p.extension().and_then(|e| e.to_str()) != Some("svg") {
        return Err(BadInput(format!(
            "--plot {}: urvc draws SVG; name the file *.svg",
            p.display()
        ))
        .into());
    }
    Ok(())
}

/// Each task's verdict on stderr: whether the correction is informative and why, its
/// warnings, and what to try when it is not.
fn print_verdicts(res: &urvc::correct::CorpusResult) {
    for t in &res.tasks {
        let Some(d) = &t.stats.diagnostics else {
            continue;
        };
        let verdict = if d.informative {
            "informative"
        } else {
            "NOT informative"
        };
        eprintln!("urvc: task {:?}: {verdict}: {}", t.task, d.reason);
        for w in &d.warnings {
            eprintln!("urvc: task {:?}: warning: {w}", t.task);
        }
        if !d.informative {
            eprintln!(
                "urvc: task {:?}: its labels are no better than time; try better embeddings (another camera, a crop of the workspace, a larger encoder) before training on them",
                t.task
            );
        }
    }
}

fn run_correction(
    episodes: &[Episode],
    params: &Params,
    coverage_any: bool,
    diagnostics: bool,
    threads: usize,
    engine: Engine,
) -> Result<urvc::correct::CorpusResult> {
    let total: u64 = {
        let mut per: std::collections::HashMap<&str, u64> = Default::default();
        for e in episodes {
            *per.entry(&e.task).or_default() += 1;
        }
        per.values().map(|n| n * n.saturating_sub(1) / 2).sum()
    };
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} episode pairs, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("correcting");
    let opts = RunOptions {
        coverage_any,
        diagnostics,
        corpus_version: 0,
        threads,
        keep_used: false,
    };
    let res = correct_corpus(episodes, params, engine, opts, &mut |d, _| {
        if d % 64 == 0 {
            bar.set_position(d);
        }
    });
    bar.finish_and_clear();
    res.map_err(|e| match e {
        CorrectError::Params(m) => BadInput(m).into(),
        other => BadInput(other.to_string()).into(),
    })
}
