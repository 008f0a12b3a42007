//! Adding an episode to its task: the pairs it is matched against (every earlier episode, or
//! those the graphs nominate), the products, and the match lists both directions update.

use super::*;

impl Writer {
    pub(super) fn add(&mut self, stored: StoredEpisode) {
        self.on_pool(|w| w.add_here(stored));
    }

    pub(super) fn add_here(&mut self, stored: StoredEpisode) {
        let member = Member::new(stored);
        let (seq, episode, g) = (member.seq, Arc::clone(&member.episode), &member.g);
        let info = Arc::clone(&member.info);
        self.task_dim
            .entry(episode.task.clone())
            .or_insert_with(|| (episode.dim, episode.id.clone()));
        self.infos.insert(seq, Arc::clone(&info));
        let episode_task = episode.task.clone();
        let ts = self.tasks.entry(episode.task.clone()).or_default();
        ts.index_pending();
        ts.poll_rebuilds();
        let slot = ts.members.len() as Slot;
        let n = episode.len();
        // The new episode meets every candidate: widened once if it is held in f16.
        let wide = episode.embeddings.view().f32();
        let t0 = Instant::now();
        let earlier: Vec<Candidate> = match &ts.index {
            None => ts
                .order
                .values()
                .map(|&slot| Candidate { slot, rows: 0..n })
                .collect(),
            Some(index) => index.candidates(EpisodeView {
                embeddings: EmbRef::F32(&wide),
                g,
                dim: episode.dim,
            }),
        };
        let cap = ts
            .index
            .as_ref()
            .and(self.opts.engine.switched_cap(&self.opts.params))
            .map(kept_cap);
        let t_nominate = t0.elapsed();
        let own_bounds = ts
            .bounds
            .as_ref()
            .map(|tb| tb.basis.rows(EmbRef::F32(&wide), episode.dim));
        let (pairs, t_against) = {
            let b = EpisodeView {
                embeddings: EmbRef::F32(&wide),
                g,
                dim: episode.dim,
            };
            // With capped lists, an earlier frame wants a representative only above the last
            // entry of its list once the list is full.
            let floors: Vec<Option<Vec<f64>>> = earlier
                .iter()
                .map(|c| {
                    let (c_max, rows) = (cap?, ts.kept.rows(c.slot)?);
                    Some((0..rows.frames()).map(|k| rows.floor(k, c_max)).collect())
                })
                .collect();
            let views: Vec<Matched<'_>> = earlier
                .iter()
                .zip(&floors)
                .filter_map(|(c, f)| Some((ts.members[c.slot as usize].as_ref()?, c, f)))
                .map(|(m, c, f)| {
                    let v = EpisodeView::of(&m.episode, &m.g);
                    let bounds = ts
                        .bounds
                        .as_ref()
                        .and_then(|tb| tb.rows.get(c.slot as usize)?.as_ref())
                        .zip(own_bounds.as_ref())
                        .map(|(ra, rb)| (ra.view(), rb.view()));
                    let wanted = Wanted {
                        a_above: f.as_deref().filter(|f| f.len() == v.len()),
                        defer_b: cap.is_some(),
                        bounds,
                    };
                    (v, c.rows.clone(), wanted)
                })
                .collect();
            let mut pairs =
                match_against(&views, b, &self.mp, self.opts.threads, &mut self.scratch);
            let t_against = t0.elapsed();
            if let Some(c) = cap {
                score_wanted(&views, b, &mut pairs, c, &self.mp, self.pool.is_some());
            }
            (pairs, t_against)
        };
        let t_pairs = t0.elapsed();
        // The new episode's own frames: one representative per earlier episode, gathered in
        // ingest order, then stably sorted by similarity so that ties keep that order.
        let pairs_matched = pairs.len();
        let mut own: Vec<Vec<(f64, FrameId)>> = vec![Vec::new(); n];
        let earlier: Vec<Slot> = earlier
            .into_iter()
            .filter(|c| ts.members[c.slot as usize].is_some())
            .map(|c| c.slot)
            .collect();
        for (&a, pair) in earlier.iter().zip(&pairs) {
            for (list, rep) in own.iter_mut().zip(&pair.b_in_a) {
                if let Some(r) = rep {
                    list.push((r.sim, ts.kept.id(a, r.k as usize)));
                }
            }
        }
        let own = Rows::from_lists(own, cap);
        // The ids the new episode's frames get.
        let own_id = ts.kept.next_id(0);
        // Each earlier frame with a representative in the new episode gains it at its place.
        // Episodes' lists are disjoint, so they are updated on several threads.
        let mut pair_of: Vec<Option<&PairMatches>> = vec![None; ts.kept.slots()];
        for (&a, p) in earlier.iter().zip(&pairs) {
            pair_of[a as usize] = Some(p);
        }
        let (all_rows, ids) = ts.kept.rows_mut();
        let mut work: Vec<(Slot, &mut Rows, &PairMatches)> = all_rows
            .filter_map(|(s, f)| pair_of[s as usize].map(|p| (s, f, p)))
            .collect();
        let members = &ts.members;
        let vectors = |s: Slot| vectors_of(members, s);
        let apply = |(a, rows, pair): &mut (Slot, &mut Rows, &PairMatches)| {
            let mut changed = Vec::new();
            for (k, rep) in pair.a_in_b.iter().enumerate() {
                if let Some(r) = rep {
                    // Not when it is below every kept one of a full list.
                    let mut exact = |id| exact_sim(ids, &vectors, (*a, k), id);
                    if rows.insert(k, r.sim, own_id + r.k, cap, &mut exact) {
                        changed.push(k as u32);
                    }
                }
            }
            (*a, changed)
        };
        let changed: Vec<(Slot, Vec<u32>)> = if self.pool.is_none() {
            work.iter_mut().map(apply).collect()
        } else {
            work.par_iter_mut().map(apply).collect()
        };
        drop(work);
        for (a, frames) in changed {
            if !frames.is_empty() {
                ts.dirty.entry(a).or_default().extend(frames);
            }
        }
        ts.kept.push(own, g);
        ts.dirty.insert(slot, (0..n as u32).collect());
        ts.order.insert(seq, slot);
        ts.frames += n;
        self.by_id
            .insert(episode.id.clone(), (episode.task.clone(), slot));
        ts.members.push(Some(member));
        let t_kept = t0.elapsed();
        if ts.index.is_some() {
            ts.unindexed.push(slot);
            if let (Some(tb), Some(rows)) = (ts.bounds.as_mut(), own_bounds) {
                if tb.rows.len() <= slot as usize {
                    tb.rows.resize_with(slot as usize + 1, || None);
                }
                tb.rows[slot as usize] = Some(rows);
            }
            tracing::debug!(
                pairs = pairs_matched,
                nominate_ms = t_nominate.as_secs_f64() * 1e3,
                pairs_ms = (t_pairs - t_nominate).as_secs_f64() * 1e3,
                wanted_ms = (t_pairs - t_against).as_secs_f64() * 1e3,
                kept_ms = (t_kept - t_pairs).as_secs_f64() * 1e3,
                "episode matched"
            );
        } else if let Engine::Hnsw {
            switch_frames,
            index,
        } = self.opts.engine
        {
            if ts.frames >= switch_frames {
                let t = Instant::now();
                let live: Vec<ToIndex<'_>> = ts
                    .order
                    .values()
                    .filter_map(|&s| {
                        let m = ts.members.get(s as usize)?.as_ref()?;
                        Some((s, ts.view(s)?, Some(&m.episode)))
                    })
                    .collect();
                let cap = self.opts.engine.switched_cap(&self.opts.params);
                let mut ip = index;
                ip.episodes_per_query = ip.episodes_per_query.max(cap.unwrap_or(0));
                let built = TaskIndex::build(ip, self.opts.params.tau, self.mp.keep, &live);
                drop(live);
                if let Some(m) = cap {
                    ts.kept.cap_all(kept_cap(m));
                }
                if cap != self.opts.params.top_m {
                    // The task's cap changed (`auto` without one): every frame is relabelled.
                    ts.all_dirty();
                }
                tracing::info!(
                    task = %episode_task,
                    frames = ts.frames,
                    episodes = built.live_episodes(),
                    secs = format!("{:.2}", t.elapsed().as_secs_f64()),
                    "task switched from the exact engine to hnsw (band graphs built)"
                );
                ts.index = Some(built);
                ts.fit_bounds(self.opts.bound_dim, index.fit_frames);
            }
        }
    }
}

/// An earlier episode to match a new one against: its view, the new episode's frames to
/// match, and the representatives wanted.
pub(super) type Matched<'v> = (EpisodeView<'v>, std::ops::Range<usize>, Wanted<'v>);

/// Scores the new episode's deferred representatives ([`Wanted::defer_b`]) that can still be
/// among its frame's best `cap`, whose list is cut to `cap` after this. For each frame, the
/// `cap`-th largest lower bound on a representative's exact score that is certain to be kept
/// is a threshold; a deferred one whose f32 score plus the f32 error bound is below it
/// ranks strictly below `cap` others, so it would be cut. Only the others are scored in f64.
pub(super) fn score_wanted(
    views: &[Matched<'_>],
    b: EpisodeView<'_>,
    pairs: &mut [PairMatches],
    cap: usize,
    mp: &MatchParams,
    parallel: bool,
) {
    // Exact scores lie within half the margin of f32 ones: a whole margin is safe.
    let margin = f64::from(nomination_margin(b.dim));
    let deferred = |p: &PairMatches, j: usize| {
        p.b_deferred
            .get(j)
            .copied()
            .filter(|&i| i != NOT_DEFERRED)
            .map(|i| (i as usize, p.b_best_band[j]))
    };
    // Frame `j`'s scores: (pair, representative) for each deferred one that can matter.
    // Frames are independent (each reads and sets only its own entries), so they are
    // scored on the writer's threads and set afterwards.
    let pairs_read: &[PairMatches] = pairs;
    let frame = |(lows, scratch): &mut (Vec<f64>, PairScratch), j: usize| {
        lows.clear();
        lows.extend(
            pairs_read
                .iter()
                .filter_map(|p| match (p.b_in_a[j], deferred(p, j)) {
                    (Some(r), _) => Some(r.sim),
                    (None, Some((_, m1))) => Some(f64::from(m1) - margin),
                    (None, None) => None,
                }),
        );
        lows.retain(|&low| low >= mp.keep);
        let threshold = if lows.len() >= cap && cap > 0 {
            *lows
                .select_nth_unstable_by(cap - 1, |x, y| y.total_cmp(x))
                .1
        } else {
            f64::NEG_INFINITY
        };
        pairs_read
            .iter()
            .zip(views)
            .enumerate()
            .filter_map(|(at, (p, (a, _, _)))| {
                let (i, m1) = deferred(p, j)?;
                (f64::from(m1) + margin >= threshold)
                    .then(|| (at, score_deferred(*a, b, (i, j), m1, mp, scratch)))
            })
            .collect::<Vec<_>>()
    };
    let init = || (Vec::with_capacity(pairs_read.len()), PairScratch::default());
    let scored: Vec<Vec<(usize, Option<Rep>)>> = if parallel {
        (0..b.len()).into_par_iter().map_init(init, frame).collect()
    } else {
        let mut state = init();
        (0..b.len()).map(|j| frame(&mut state, j)).collect()
    };
    for (j, frame) in scored.into_iter().enumerate() {
        for (at, rep) in frame {
            pairs[at].b_in_a[j] = rep;
        }
    }
}

/// Matches `b`, on the given frames, against each of `earlier` (as `a`), on up to
/// `threads` threads.
pub(super) fn match_against(
    earlier: &[Matched<'_>],
    b: EpisodeView<'_>,
    mp: &MatchParams,
    threads: usize,
    scratch: &mut Vec<PairScratch>,
) -> Vec<PairMatches> {
    let threads = threads.clamp(1, earlier.len().max(1));
    if scratch.len() < threads {
        scratch.resize_with(threads, PairScratch::default);
    }
    if threads == 1 {
        let s = &mut scratch[0];
        return earlier
            .iter()
            .map(|(a, rows, w)| match_pair_rows_wanted(*a, b, rows.clone(), mp, *w, s))
            .collect();
    }
    // Each worker takes the next episode when it is done with one (pairs differ widely in
    // size: their frame ranges and how much of them the bounds skip); results are put back
    // in order.
    let next = AtomicUsize::new(0);
    let mut parts: Vec<Vec<(usize, PairMatches)>> = (0..threads).map(|_| Vec::new()).collect();
    rayon::scope(|sc| {
        for (s, part) in scratch.iter_mut().zip(parts.iter_mut()) {
            let next = &next;
            sc.spawn(move |_| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some((a, rows, w)) = earlier.get(i) else {
                    break;
                };
                part.push((i, match_pair_rows_wanted(*a, b, rows.clone(), mp, *w, s)));
            });
        }
    });
    let mut out: Vec<Option<PairMatches>> = (0..earlier.len()).map(|_| None).collect();
    for (i, p) in parts.into_iter().flatten() {
        out[i] = Some(p);
    }
    out.into_iter().map(Option::unwrap_or_default).collect()
}
