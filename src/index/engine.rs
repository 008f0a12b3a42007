//! Which engine finds the episode pairs to match, from configuration to the run: one type
//! for the batch commands and the service.
//!
//! [`EngineKind`] is what a user names (`engine.kind`, `URVC_ENGINE`, `--engine`; serde and
//! clap read the same enum); [`Engine`] is what runs, with the settings the `hnsw` engine
//! needs; [`BandNomination`] is the `hnsw` engine's [`PairSource`] for a batch run; the
//! service's writer nominates pairs episode by episode with the same graphs.

use serde::{Deserialize, Serialize};

use super::{candidate_pairs, recorded, IndexParams};
use crate::correct::exact::EpisodeView;
use crate::correct::{PairList, PairSource};
use crate::model::Params;

/// The cap the `hnsw` engine uses when none is given (bench/RESULTS.md, hnsw agreement).
pub const DEFAULT_HNSW_TOP_M: usize = 24;

/// The engine a user names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EngineKind {
    /// Every in-band pair by blocked matrix products: the reference.
    Exact,
    /// Band-partitioned HNSW graphs nominate the episode pairs to match (needs a cap m;
    /// default 24): for corpora of thousands of episodes.
    Hnsw,
    /// The service's default: each task exact (SPEC's labels, uncapped unless a cap is given)
    /// until it holds `engine.auto_switch_frames` frames, then hnsw.
    #[default]
    Auto,
}

impl EngineKind {
    /// The name as configuration writes it.
    pub fn as_str(self) -> &'static str {
        match self {
            EngineKind::Exact => "exact",
            EngineKind::Hnsw => "hnsw",
            EngineKind::Auto => "auto",
        }
    }

    /// The engine this names: `hnsw` switches once a task holds enough frames to fit the
    /// projection (`index.fit_frames`), `auto` at `auto_switch_frames`.
    pub fn engine(self, index: IndexParams, auto_switch_frames: usize) -> Engine {
        match self {
            EngineKind::Exact => Engine::Exact,
            EngineKind::Hnsw => Engine::Hnsw {
                switch_frames: index.fit_frames,
                index,
            },
            EngineKind::Auto => Engine::Hnsw {
                switch_frames: auto_switch_frames,
                index,
            },
        }
    }

    /// Whether this engine caps every task from its first episode ([`DEFAULT_HNSW_TOP_M`]
    /// when none is given). `auto` caps a task only once it has switched to hnsw
    /// ([`Engine::switched_cap`]), so that below the switch its labels are `exact`'s.
    pub fn needs_cap(self) -> bool {
        self == EngineKind::Hnsw
    }
}

impl std::fmt::Display for EngineKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for EngineKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "exact" => Ok(EngineKind::Exact),
            "hnsw" => Ok(EngineKind::Hnsw),
            "auto" => Ok(EngineKind::Auto),
            other => Err(format!(
                "engine.kind is {other:?}; expected \"exact\", \"hnsw\" or \"auto\""
            )),
        }
    }
}

impl<'de> Deserialize<'de> for EngineKind {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?
            .parse()
            .map_err(serde::de::Error::custom)
    }
}

/// Which engine finds the episode pairs a new episode is matched against.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Engine {
    /// Every earlier episode of the task: incremental = batch, exactly.
    #[default]
    Exact,
    /// Exact until a task holds `switch_frames` frames, then the pairs its band graphs
    /// nominate (needs a cap m).
    Hnsw {
        switch_frames: usize,
        #[serde(deserialize_with = "recorded")]
        index: IndexParams,
    },
}

impl Engine {
    /// `exact` or `hnsw`, as stats report it.
    pub fn name(&self) -> &'static str {
        match self {
            Engine::Exact => "exact",
            Engine::Hnsw { .. } => "hnsw",
        }
    }

    /// Whether state (kept lists, graphs, saved labels) made by `other` serves this engine
    /// ([`IndexParams::same_state`]).
    pub fn same_state(&self, other: &Engine) -> bool {
        match (self, other) {
            (Engine::Exact, Engine::Exact) => true,
            (
                Engine::Hnsw {
                    switch_frames: a,
                    index: ia,
                },
                Engine::Hnsw {
                    switch_frames: b,
                    index: ib,
                },
            ) => a == b && ia.same_state(ib),
            _ => false,
        }
    }

    /// The cap a task matched by this engine's graphs uses: `params`' own, else
    /// [`DEFAULT_HNSW_TOP_M`] (the graphs nominate a bounded number of episodes, so an
    /// uncapped list would depend on how many they nominate); none with the exact engine.
    pub fn switched_cap(&self, params: &Params) -> Option<usize> {
        match self {
            Engine::Exact => params.top_m,
            Engine::Hnsw { .. } => Some(params.top_m.unwrap_or(DEFAULT_HNSW_TOP_M)),
        }
    }

    /// The parameters a task is labelled with: `params`, with the cap of
    /// [`Engine::switched_cap`] once the task has `switched` to the graphs.
    pub fn task_params(&self, params: &Params, switched: bool) -> Params {
        Params {
            top_m: if switched {
                self.switched_cap(params)
            } else {
                params.top_m
            },
            ..*params
        }
    }

    /// Checks that `params` suit a batch run of this engine (the hnsw engine needs a cap, as a
    /// batch labels every frame with the parameters it is given), naming the key.
    pub fn check(&self, params: &Params) -> Result<(), String> {
        if let Engine::Hnsw { index, .. } = self {
            if params.top_m.is_none() {
                return Err("the hnsw engine needs a cap: set top_m (--top-m)".into());
            }
            index.validate(params.tau)?;
        }
        Ok(())
    }

    /// The pairs a batch run of this engine matches.
    pub fn pair_source(&self) -> Box<dyn PairSource> {
        match *self {
            Engine::Exact => Box::new(crate::correct::AllPairs),
            Engine::Hnsw {
                index,
                switch_frames,
            } => Box::new(BandNomination {
                index,
                switch_frames,
            }),
        }
    }
}

/// The `hnsw` engine's pairs for a batch run: those the band graphs nominate, exactly as the
/// service adds the episodes one at a time ([`candidate_pairs`]).
#[derive(Debug, Clone, Copy)]
pub struct BandNomination {
    pub index: IndexParams,
    pub switch_frames: usize,
}

impl PairSource for BandNomination {
    fn pairs(&self, views: &[EpisodeView<'_>], params: &Params, keep: f64) -> PairList {
        let mut ip = self.index;
        ip.episodes_per_query = ip.episodes_per_query.max(params.top_m.unwrap_or(0));
        candidate_pairs(views, params.tau, keep, &ip, self.switch_frames)
    }
}

/// Corrects every task of a corpus with `engine` (the batch commands' entry): SPEC's labels
/// with the exact engine, the nominated pairs' with hnsw. See
/// [`crate::correct::correct_corpus`].
pub fn correct_corpus(
    episodes: &[crate::model::Episode],
    params: &Params,
    engine: Engine,
    opts: crate::correct::RunOptions,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<crate::correct::CorpusResult, crate::correct::CorrectError> {
    engine
        .check(params)
        .map_err(crate::correct::CorrectError::Params)?;
    crate::correct::correct_corpus(episodes, params, opts, &*engine.pair_source(), progress)
}

/// Corrects one task's episodes (of one dimension, in ingest order) with `engine`. See
/// [`crate::correct::correct_task`].
pub fn correct_task(
    task: &str,
    episodes: &[&crate::model::Episode],
    params: &Params,
    engine: Engine,
    opts: crate::correct::RunOptions,
    progress: &mut dyn FnMut(u64),
) -> crate::correct::TaskResult {
    crate::correct::correct_task(
        task,
        episodes,
        params,
        opts,
        &*engine.pair_source(),
        progress,
    )
}
