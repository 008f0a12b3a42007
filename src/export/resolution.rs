//! Labels at dataset resolution (SPEC §4): one label for every frame of the recording an
//! episode stands for, not only for the frames that were embedded.
//!
//! LeRobot's RA-BC loader and frame-signal reader look progress up for every frame of a
//! dataset, and openpi's prompts are per frame, while urvc embeds a subsample (MCAP
//! recordings at `fps`, LeRobot imports at `--fps`/`--stride`). So frame `k = 0 … T−1` of an
//! episode with `T = num_frames` gets:
//!
//! - `ĝ_k` by linear interpolation in frame index between the nearest stored frames (the
//!   first stored value before the first stored frame, the last after the last); at a stored
//!   frame it is that frame's SPEC §2 value exactly;
//! - `g_k = (k + 1) / T`;
//! - the horizon advantage of SPEC §2 on that series (`H = max(1, round(h · T))` frames);
//! - the positive split of SPEC §2 over all such frames of the task (`N` counts dataset
//!   frames; ties: earlier-ingested episode, then smaller `k`);
//! - `measured`: whether frame `k` is one of the stored frames.
//!
//! An episode stored at full resolution (`frame_index = 0 … T−1`) gets its SPEC §2 labels
//! back unchanged.

use std::collections::HashMap;

use crate::correct::advantage::{advantage, positive_labels};

use super::{ExportCorpus, ExportError};

/// Rows one export may hold: the labels are built in memory, and a `num_frames` in the
/// billions is a mistake in the input rather than a recording.
pub const MAX_EXPORT_ROWS: u64 = 1 << 31;

/// One episode's labels for every frame of its recording.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseLabels {
    /// `ĝ` per dataset frame.
    pub corrected: Vec<f64>,
    /// `g = (k + 1) / T` per dataset frame.
    pub time: Vec<f64>,
    pub advantage: Vec<f64>,
    pub positive: Vec<bool>,
    /// Whether the frame was embedded (its `ĝ` is measured, not interpolated).
    pub measured: Vec<bool>,
}

impl DenseLabels {
    /// Frames of the recording.
    pub fn len(&self) -> usize {
        self.corrected.len()
    }

    /// Whether the recording has no frame (never, for a validated episode).
    pub fn is_empty(&self) -> bool {
        self.corrected.is_empty()
    }
}

/// `ĝ` for every frame `0 … num_frames−1`, interpolated linearly in frame index between the
/// stored frames `frame_index` (strictly increasing, each `< num_frames`) with values
/// `corrected`; constant before the first and after the last stored frame.
pub fn interpolate(frame_index: &[u64], corrected: &[f64], num_frames: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(num_frames);
    let (Some(&first), Some(&last)) = (corrected.first(), corrected.last()) else {
        return vec![0.0; num_frames];
    };
    let mut j = 0usize;
    for k in 0..num_frames as u64 {
        while j + 1 < frame_index.len() && frame_index[j + 1] <= k {
            j += 1;
        }
        let v = if k <= frame_index[0] {
            first
        } else if j + 1 >= frame_index.len() {
            last
        } else {
            let (a, b) = (frame_index[j], frame_index[j + 1]);
            if k == a {
                corrected[j]
            } else {
                let t = (k - a) as f64 / (b - a) as f64;
                corrected[j] + t * (corrected[j + 1] - corrected[j])
            }
        };
        out.push(v);
    }
    out
}

/// The dataset-resolution labels of every exported episode, by episode id.
pub fn dense_labels(corpus: &ExportCorpus) -> Result<HashMap<String, DenseLabels>, ExportError> {
    let rows: u64 = corpus
        .tasks
        .values()
        .flat_map(|t| t.episodes.iter())
        .map(|e| e.num_frames)
        .fold(0u64, u64::saturating_add);
    if rows > MAX_EXPORT_ROWS {
        let (id, n) = corpus
            .tasks
            .values()
            .flat_map(|t| t.episodes.iter())
            .map(|e| (e.labels.episode_id.as_str(), e.num_frames))
            .max_by_key(|&(_, n)| n)
            .unwrap_or(("", 0));
        return Err(ExportError::TooManyRows {
            rows,
            max: MAX_EXPORT_ROWS,
            largest: id.to_string(),
            largest_frames: n,
        });
    }
    let mut out = HashMap::new();
    for task in corpus.tasks.values() {
        let mut dense: Vec<(String, DenseLabels)> = Vec::with_capacity(task.episodes.len());
        for e in &task.episodes {
            let l = &e.labels;
            let n = e.num_frames as usize;
            let corrected = interpolate(&l.frame_index, &l.corrected, n);
            let time = (0..n).map(|k| (k as f64 + 1.0) / n as f64).collect();
            let adv = advantage(&corrected, task.params.horizon);
            let mut measured = vec![false; n];
            for &f in l.frame_index.iter() {
                if let Some(m) = measured.get_mut(f as usize) {
                    *m = true;
                }
            }
            dense.push((
                l.episode_id.clone(),
                DenseLabels {
                    corrected,
                    time,
                    advantage: adv,
                    positive: Vec::new(),
                    measured,
                },
            ));
        }
        let advs: Vec<&[f64]> = dense.iter().map(|(_, d)| d.advantage.as_slice()).collect();
        let positive = positive_labels(&advs, task.params.positive_frac);
        for ((id, mut d), p) in dense.into_iter().zip(positive) {
            d.positive = p;
            out.insert(id, d);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::export::{ExportEpisode, ExportTask};
    use crate::model::{Labels, Params};

    #[test]
    fn interpolation_is_linear_between_stored_frames_and_flat_outside() {
        // Stored frames 2, 4 and 8 of a 10-frame recording.
        let v = interpolate(&[2, 4, 8], &[0.2, 0.6, 0.4], 10);
        let want = [0.2, 0.2, 0.2, 0.4, 0.6, 0.55, 0.5, 0.45, 0.4, 0.4];
        assert_eq!(v.len(), 10);
        for (k, (a, b)) in v.iter().zip(want).enumerate() {
            assert!((a - b).abs() < 1e-12, "frame {k}: {a} vs {b}");
        }
        // At a stored frame the value is the stored one, bit for bit.
        assert_eq!(v[4].to_bits(), 0.6f64.to_bits());
        assert_eq!(interpolate(&[0], &[0.7], 3), vec![0.7; 3]);
    }

    fn episode(id: &str, frame_index: &[u64], corrected: &[f64], num_frames: u64) -> ExportEpisode {
        let n = frame_index.len();
        ExportEpisode {
            labels: Labels {
                episode_id: id.into(),
                task: "t".into(),
                corpus_version: 1,
                frame_index: frame_index.into(),
                g: frame_index
                    .iter()
                    .map(|&i| (i as f64 + 1.0) / num_frames as f64)
                    .collect(),
                corrected: corrected.into(),
                advantage: vec![0.0; n].into(),
                positive: vec![false; n].into(),
                num_matches: vec![0; n].into(),
            },
            num_frames,
            meta: None,
        }
    }

    fn corpus(eps: Vec<ExportEpisode>, params: Params) -> ExportCorpus {
        ExportCorpus {
            corpus_version: 1,
            order: eps.iter().map(|e| e.labels.episode_id.clone()).collect(),
            tasks: BTreeMap::from([(
                "t".to_string(),
                ExportTask {
                    params,
                    episodes: eps,
                },
            )]),
        }
    }

    #[test]
    fn full_resolution_episodes_keep_their_spec_labels() {
        let params = Params::default();
        let a: Vec<f64> = (0..20).map(|k| ((k * 7) % 11) as f64 / 11.0).collect();
        let b: Vec<f64> = (0..15).map(|k| (k as f64 / 15.0).sqrt()).collect();
        let idx_a: Vec<u64> = (0..20).collect();
        let idx_b: Vec<u64> = (0..15).collect();
        let c = corpus(
            vec![episode("a", &idx_a, &a, 20), episode("b", &idx_b, &b, 15)],
            params,
        );
        let d = dense_labels(&c).expect("dense");
        let (adv_a, adv_b) = (advantage(&a, params.horizon), advantage(&b, params.horizon));
        let pos = positive_labels(&[&adv_a, &adv_b], params.positive_frac);
        assert_eq!(d["a"].corrected, a);
        assert_eq!(d["a"].advantage, adv_a);
        assert_eq!(d["a"].positive, pos[0]);
        assert_eq!(d["b"].positive, pos[1]);
        assert!(d["a"].measured.iter().all(|&m| m));
        assert_eq!(d["b"].time[14], 1.0);
    }

    #[test]
    fn subsampled_episodes_are_labelled_per_dataset_frame() {
        let params = Params {
            horizon: 0.1,
            positive_frac: 0.25,
            ..Params::default()
        };
        // 3 stored frames of a 20-frame recording; a second episode with 2 of 12.
        let c = corpus(
            vec![
                episode("a", &[0, 10, 19], &[0.05, 0.9, 0.6], 20),
                episode("b", &[3, 11], &[0.3, 0.95], 12),
            ],
            params,
        );
        let d = dense_labels(&c).expect("dense");
        let a = &d["a"];
        assert_eq!(a.len(), 20);
        assert_eq!(
            a.measured.iter().filter(|&&m| m).count(),
            3,
            "stored frames are measured"
        );
        assert!(a.measured[10] && !a.measured[11]);
        // Frame 5 lies halfway between frames 0 and 10.
        assert!((a.corrected[5] - 0.475).abs() < 1e-12);
        // H = round(0.1 · 20) = 2 dataset frames.
        assert!((a.advantage[0] - (a.corrected[2] - a.corrected[0])).abs() < 1e-15);
        // ceil(0.25 · 32) = 8 positives over the task's 32 dataset frames.
        let positives = a
            .positive
            .iter()
            .chain(&d["b"].positive)
            .filter(|&&p| p)
            .count();
        assert_eq!(positives, 8);
        // Before its first stored frame, b is flat at its first value.
        assert_eq!(&d["b"].corrected[..4], &[0.3; 4]);
    }

    #[test]
    fn absurd_recording_lengths_are_refused_by_name() {
        let c = corpus(
            vec![episode("huge", &[0], &[1.0], MAX_EXPORT_ROWS + 1)],
            Params::default(),
        );
        let e = dense_labels(&c).expect_err("too many rows");
        assert!(e.to_string().contains("huge"), "{e}");
    }
}
