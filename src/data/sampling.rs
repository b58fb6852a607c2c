//! Which instructions go in a batch, which clip stands for each, and which frames of it.
//!
//! An epoch is one pass over the distinct instructions in an order shuffled from (seed, epoch);
//! batch `b` of the epoch takes the next `batch_size` of them, so no batch holds one instruction
//! twice (a duplicate would be a false negative for the InfoNCE loss). The remainder that does not
//! fill a batch is left out of that epoch, as `drop_last` does in the official loader. With
//! mirrored pairs given ([`Sampler::with_pairs`]), a pair is shuffled as one unit and kept in one
//! batch, so every batch holds both "open X" and "close X" whenever it holds either: the twin is
//! then a negative of the other in both directions of the loss, the one negative that single
//! frames cannot tell apart. With neighbour lists given ([`Sampler::with_neighbours`]), the
//! shuffled units are then visited breadth first over them, so near-duplicate instructions fill
//! the same batches as one another's hard negatives. Every random
//! choice of a sample comes from its own generator seeded by (seed, epoch, sample index), so a
//! batch is the same whichever thread builds it and whenever.

use crate::error::{Error, Result};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// How the frames of a segment are drawn from a clip `[start, stop]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SamplingMode {
    /// F distinct frames uniformly at random, sorted (the official code's `random.sample`).
    #[default]
    Official,
    /// Start uniform, then each next frame uniform among the frames after the previous one
    /// (section 3.2 of the paper and its appendix), leaving room for the frames still to come.
    Paper,
    /// VIP's four frames, LIV's five and R3M's five, in their official stacking order
    /// ([`super::baseline_frames`]); chosen with the loss, not by `--sampling`.
    Vip,
    Liv,
    R3m,
}

impl SamplingMode {
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "official" => Ok(SamplingMode::Official),
            "paper" => Ok(SamplingMode::Paper),
            other => Err(format!("unknown sampling mode '{other}' (expected official or paper)")),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            SamplingMode::Official => "official",
            SamplingMode::Paper => "paper",
            SamplingMode::Vip => "vip",
            SamplingMode::Liv => "liv",
            SamplingMode::R3m => "r3m",
        }
    }

    /// The frames per segment this mode always draws, when it fixes them (the baselines').
    pub fn fixed_frames(self) -> Option<usize> {
        match self {
            SamplingMode::Official | SamplingMode::Paper => None,
            SamplingMode::Vip => Some(4),
            SamplingMode::Liv | SamplingMode::R3m => Some(5),
        }
    }
}

impl std::fmt::Display for SamplingMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Draws `count` frame numbers from the clip `start..=stop`, in time order (the baselines'
/// modes: in their stacking order, `count` being theirs).
///
/// Both modes give strictly increasing frames when the clip has at least `count` frames. A clip
/// shorter than that gives every frame once and the rest drawn again uniformly (sorted, so some
/// frames repeat): a short clip still yields a segment instead of ending the run.
pub fn sample_frames(
    mode: SamplingMode,
    start: u32,
    stop: u32,
    count: usize,
    rng: &mut impl Rng,
) -> Vec<u32> {
    if mode.fixed_frames().is_some() {
        return super::baseline_frames::draw(mode, start, stop, rng);
    }
    let len = (stop - start) as usize + 1;
    if count == 0 {
        return Vec::new();
    }
    if len < count {
        let mut frames: Vec<u32> = (start..=stop).collect();
        for _ in len..count {
            frames.push(rng.random_range(start..=stop));
        }
        frames.sort_unstable();
        return frames;
    }
    match mode {
        SamplingMode::Official => {
            let mut frames: Vec<u32> =
                rand::seq::index::sample(rng, len, count).into_iter().map(|i| start + i as u32).collect();
            frames.sort_unstable();
            frames
        }
        // Paper (the baselines' modes were drawn above).
        _ => {
            let mut frames = Vec::with_capacity(count);
            let mut lo = start;
            for k in 0..count {
                // Frame k may go no later than leaves one frame for each still to draw.
                let hi = stop - (count - 1 - k) as u32;
                let f = rng.random_range(lo..=hi);
                frames.push(f);
                lo = f + 1;
            }
            frames
        }
    }
}

/// Mixes a seed with two counters into a well-spread 64-bit seed (splitmix64 finaliser).
pub fn mix_seed(seed: u64, a: u64, b: u64) -> u64 {
    fn fin(mut z: u64) -> u64 {
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    let mut h = fin(seed.wrapping_add(0x9e37_79b9_7f4a_7c15));
    h = fin(h ^ a.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    fin(h ^ b.wrapping_mul(0xc2b2_ae3d_27d4_eb4f).wrapping_add(1))
}

/// For each instruction, the others of the same length in words that differ from it in exactly
/// one word (case-insensitive): "open the red box" has "open the blue box" and "close the red
/// box". These are the negatives a model confuses first, the pairs that a change of colour, object
/// or direction alone tells apart. Found through one wildcard key per word position, so the cost
/// grows with the instructions' count and length, not with their square.
pub fn one_word_neighbours(texts: &[&str]) -> Vec<Vec<u32>> {
    let words: Vec<Vec<String>> =
        texts.iter().map(|t| t.split_whitespace().map(|w| w.to_lowercase()).collect()).collect();
    let mut by_key: std::collections::HashMap<(usize, Vec<&str>), Vec<u32>> = Default::default();
    for (i, w) in words.iter().enumerate() {
        for k in 0..w.len() {
            let key: Vec<&str> =
                w.iter().enumerate().map(|(j, s)| if j == k { "" } else { s.as_str() }).collect();
            by_key.entry((k, key)).or_default().push(i as u32);
        }
    }
    let mut neighbours = vec![Vec::new(); texts.len()];
    // A group gives every pair of its members, so a huge one (the single-word instructions of a
    // large dataset, all one wildcard apart) would cost its size squared for negatives that are
    // no nearer than any other; such groups link nothing, which bounds the lists' total length
    // at MAX_GROUP per word of every instruction.
    for group in by_key.values().filter(|g| g.len() <= MAX_GROUP) {
        for &a in group {
            // Identical texts (after case folding) share every key; they are not near-duplicates.
            neighbours[a as usize]
                .extend(group.iter().copied().filter(|&b| b != a && words[b as usize] != words[a as usize]));
        }
    }
    for list in &mut neighbours {
        list.sort_unstable();
        list.dedup();
    }
    neighbours
}

/// The largest set of instructions one wildcard apart that [`one_word_neighbours`] links.
const MAX_GROUP: usize = 1024;

/// Tag that keeps the epoch shuffle's generator apart from the samples'.
const SHUFFLE_STREAM: u64 = u64::MAX;

/// Batches of distinct instructions, epoch by epoch.
#[derive(Clone, Debug)]
pub struct Sampler {
    pub instructions: usize,
    pub batch_size: usize,
    pub frames: usize,
    pub mode: SamplingMode,
    pub seed: u64,
    /// Mirrored pairs of instruction indices kept in one batch (empty: plain shuffling).
    pub pairs: Vec<[u32; 2]>,
    /// Each instruction's near-duplicates (see [`one_word_neighbours`]), packed into the same
    /// batches as hard negatives (empty: no clustering).
    pub neighbours: Vec<Vec<u32>>,
}

impl Sampler {
    /// Checks that `instructions` distinct instructions fill at least one batch.
    pub fn new(
        instructions: usize,
        batch_size: usize,
        frames: usize,
        mode: SamplingMode,
        seed: u64,
    ) -> Result<Sampler> {
        if batch_size == 0 {
            return Err(Error::invalid("sampler", "the batch size must be at least 1"));
        }
        if frames == 0 {
            return Err(Error::invalid("sampler", "a segment needs at least 1 frame"));
        }
        if let Some(fixed) = mode.fixed_frames().filter(|&f| f != frames) {
            return Err(Error::invalid(
                "sampler",
                format!("{mode} sampling draws {fixed} frames per segment, not {frames}"),
            ));
        }
        if instructions < batch_size {
            return Err(Error::invalid(
                "sampler",
                format!(
                    "a batch of {batch_size} needs {batch_size} distinct instructions, but the dataset has \
                     {instructions}"
                ),
            ));
        }
        Ok(Sampler {
            instructions,
            batch_size,
            frames,
            mode,
            seed,
            pairs: Vec::new(),
            neighbours: Vec::new(),
        })
    }

    /// Keeps each pair of instruction indices in one batch. An index may be in one pair only, the
    /// two sides must differ, and every index must be below the instruction count.
    pub fn with_pairs(mut self, pairs: Vec<[u32; 2]>) -> Result<Sampler> {
        let mut seen = vec![false; self.instructions];
        for &[a, b] in &pairs {
            for i in [a, b] {
                let slot = seen.get_mut(i as usize).ok_or_else(|| {
                    Error::invalid(
                        "sampler",
                        format!("pair ({a}, {b}) names instruction {i} of {}", self.instructions),
                    )
                })?;
                if *slot {
                    return Err(Error::invalid("sampler", format!("instruction {i} is in two pairs")));
                }
                *slot = true;
            }
        }
        self.pairs = pairs;
        Ok(self)
    }

    /// Packs each instruction's `neighbours[i]` (indices below the instruction count) into the
    /// batches around it: the epoch's shuffled units are visited breadth first over this graph,
    /// so a batch is made of clusters of near-duplicate instructions, each the others' hardest
    /// negatives. The relation is taken as symmetric; an empty list leaves plain shuffling.
    pub fn with_neighbours(mut self, neighbours: Vec<Vec<u32>>) -> Result<Sampler> {
        if !neighbours.is_empty() && neighbours.len() != self.instructions {
            return Err(Error::invalid(
                "sampler",
                format!("{} neighbour lists for {} instructions", neighbours.len(), self.instructions),
            ));
        }
        if let Some(&bad) = neighbours.iter().flatten().find(|&&j| j as usize >= self.instructions) {
            return Err(Error::invalid(
                "sampler",
                format!("a neighbour list names instruction {bad} of {}", self.instructions),
            ));
        }
        self.neighbours = neighbours;
        Ok(self)
    }

    /// Full batches in one pass over the instructions.
    pub fn batches_per_epoch(&self) -> u64 {
        (self.instructions / self.batch_size) as u64
    }

    /// The instruction order of an epoch.
    pub fn epoch_order(&self, epoch: u64) -> Vec<u32> {
        let mut rng = StdRng::seed_from_u64(mix_seed(self.seed, epoch, SHUFFLE_STREAM));
        if self.pairs.is_empty() && self.neighbours.is_empty() {
            let mut order: Vec<u32> = (0..self.instructions as u32).collect();
            order.shuffle(&mut rng);
            return order;
        }
        self.paired_order(&mut rng)
    }

    /// Pairs and the unpaired instructions shuffled as units (reordered into clusters when there are
    /// neighbour lists, [`Sampler::clustered`]), then packed into batches so that no
    /// pair straddles a batch boundary: when a batch has one place left and the next unit is a
    /// pair, the next single instruction fills the place (a pair is split only when no single is
    /// left to take it, or when the batch size is 1).
    fn paired_order(&self, rng: &mut StdRng) -> Vec<u32> {
        let mut paired = vec![false; self.instructions];
        let mut units: Vec<Vec<u32>> = Vec::with_capacity(self.instructions);
        for &[a, b] in &self.pairs {
            paired[a as usize] = true;
            paired[b as usize] = true;
            units.push(vec![a, b]);
        }
        units.extend((0..self.instructions as u32).filter(|&i| !paired[i as usize]).map(|i| vec![i]));
        units.shuffle(rng);
        if !self.neighbours.is_empty() {
            units = self.clustered(units);
        }
        // Which member of a pair comes first is shuffled too (it decides which one a split keeps).
        for u in units.iter_mut().filter(|u| u.len() == 2) {
            if rng.random::<bool>() {
                u.swap(0, 1);
            }
        }
        let mut order = Vec::with_capacity(self.instructions);
        let mut pending: std::collections::VecDeque<Vec<u32>> = units.into();
        while let Some(unit) = pending.pop_front() {
            let room = self.batch_size - order.len() % self.batch_size;
            if unit.len() > room
                && let Some(k) = pending.iter().position(|u| u.len() <= room)
            {
                let fill = pending.remove(k).expect("position is in range");
                order.extend(fill);
                pending.push_front(unit);
                continue;
            }
            order.extend(unit);
        }
        order
    }

    /// The shuffled units reordered breadth first over the neighbour graph (two units are
    /// neighbours when any of their members are), starting from each unvisited unit in shuffled
    /// order and taking neighbours in shuffled order too, so the epoch stays random while
    /// near-duplicates come out next to each other.
    fn clustered(&self, units: Vec<Vec<u32>>) -> Vec<Vec<u32>> {
        let mut unit_of = vec![0usize; self.instructions];
        for (u, members) in units.iter().enumerate() {
            for &i in members {
                unit_of[i as usize] = u;
            }
        }
        let mut adjacent: Vec<Vec<usize>> = vec![Vec::new(); units.len()];
        for (i, list) in self.neighbours.iter().enumerate() {
            for &j in list {
                let (a, b) = (unit_of[i], unit_of[j as usize]);
                if a != b {
                    adjacent[a].push(b);
                    adjacent[b].push(a);
                }
            }
        }
        for list in &mut adjacent {
            // Unit numbers are shuffled positions: sorting keeps the visit random and repeatable.
            list.sort_unstable();
            list.dedup();
        }
        let mut seen = vec![false; units.len()];
        let mut visit = Vec::with_capacity(units.len());
        for root in 0..units.len() {
            if seen[root] {
                continue;
            }
            seen[root] = true;
            let mut queue = std::collections::VecDeque::from([root]);
            while let Some(u) = queue.pop_front() {
                visit.push(u);
                for &v in &adjacent[u] {
                    if !seen[v] {
                        seen[v] = true;
                        queue.push_back(v);
                    }
                }
            }
        }
        let mut units: Vec<Option<Vec<u32>>> = units.into_iter().map(Some).collect();
        visit.into_iter().map(|u| units[u].take().expect("each unit is visited once")).collect()
    }

    /// The instructions of batch `batch` of an epoch, given that epoch's order.
    pub fn batch_of<'a>(&self, order: &'a [u32], batch: u64) -> &'a [u32] {
        let b = batch as usize * self.batch_size;
        &order[b..b + self.batch_size]
    }

    /// The generator of sample `j` of batch `batch`: a function of (seed, epoch, index) only.
    pub fn sample_rng(&self, epoch: u64, batch: u64, j: usize) -> StdRng {
        let index = batch * self.batch_size as u64 + j as u64;
        StdRng::seed_from_u64(mix_seed(self.seed, epoch, index))
    }

    /// The frames of one segment from clip `start..=stop`.
    pub fn frames_of(&self, start: u32, stop: u32, rng: &mut impl Rng) -> Vec<u32> {
        sample_frames(self.mode, start, stop, self.frames, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batches(s: &Sampler, epoch: u64) -> Vec<Vec<u32>> {
        let order = s.epoch_order(epoch);
        (0..s.batches_per_epoch()).map(|b| s.batch_of(&order, b).to_vec()).collect()
    }

    #[test]
    fn paired_orders_are_deterministic_permutations() {
        // 11 instructions, 4 pairs and 3 singles, batch sizes that make the packing work.
        let pairs = vec![[0, 5], [1, 2], [7, 10], [3, 9]];
        for batch_size in [1, 2, 3, 4, 5] {
            let s = Sampler::new(11, batch_size, 2, SamplingMode::Official, 7).unwrap();
            let s = s.with_pairs(pairs.clone()).unwrap();
            for epoch in 0..20 {
                let mut order = s.epoch_order(epoch);
                assert_eq!(order, s.epoch_order(epoch), "deterministic");
                order.sort_unstable();
                assert_eq!(order, (0..11).collect::<Vec<u32>>());
            }
        }
    }

    #[test]
    fn a_single_fills_the_last_place_before_a_pair() {
        // Two pairs and one single in batches of 3: the single always pads the batch that
        // holds one pair, so the first batch is a whole pair and the single.
        let s = Sampler::new(5, 3, 2, SamplingMode::Official, 1)
            .unwrap()
            .with_pairs(vec![[0, 1], [2, 3]])
            .unwrap();
        for epoch in 0..30 {
            let b = &batches(&s, epoch)[0];
            assert!(b.contains(&4), "{b:?}");
            assert!((b.contains(&0) && b.contains(&1)) || (b.contains(&2) && b.contains(&3)), "{b:?}");
        }
    }

    #[test]
    fn every_batch_of_an_all_paired_dataset_holds_whole_pairs() {
        let pairs: Vec<[u32; 2]> = (0..30).map(|k| [2 * k, 2 * k + 1]).collect();
        let s = Sampler::new(60, 32, 2, SamplingMode::Official, 3).unwrap().with_pairs(pairs).unwrap();
        for epoch in 0..50 {
            for b in batches(&s, epoch) {
                for &i in &b {
                    assert!(b.contains(&(i ^ 1)), "instruction {i} without its twin in {b:?}");
                }
            }
        }
        // Without pairs the same seed mixes the twins freely: some batch misses a twin.
        let plain = Sampler::new(60, 32, 2, SamplingMode::Official, 3).unwrap();
        let split = (0..50).flat_map(|e| batches(&plain, e)).any(|b| b.iter().any(|i| !b.contains(&(i ^ 1))));
        assert!(split);
    }

    #[test]
    fn one_word_neighbours_differ_in_exactly_one_word() {
        let texts = [
            "open the red box",
            "open the blue box",
            "Close the red box",
            "open the blue drawer",
            "open the red box slowly",
            "open  the RED box",
        ];
        let n = one_word_neighbours(&texts);
        // Case and spacing do not count: 0 and 5 are the same words, so neither lists the other.
        assert_eq!(n[0], vec![1, 2]);
        assert_eq!(n[5], vec![1, 2]);
        assert_eq!(n[1], vec![0, 3, 5]);
        assert_eq!(n[2], vec![0, 5]);
        assert_eq!(n[3], vec![1]);
        assert!(n[4].is_empty(), "another length is never a neighbour: {:?}", n[4]);
        // A group past MAX_GROUP links nothing: 1500 one-word instructions, then two of two words.
        let mut many: Vec<String> = (0..1500).map(|i| format!("w{i}")).collect();
        many.extend(["open a".to_string(), "open b".to_string()]);
        let refs: Vec<&str> = many.iter().map(|s| s.as_str()).collect();
        let n = one_word_neighbours(&refs);
        assert!(n[..1500].iter().all(|l| l.is_empty()));
        assert_eq!((n[1500].as_slice(), n[1501].as_slice()), ([1501].as_slice(), [1500].as_slice()));
    }

    /// The synthetic grammar's shape: 5 families x 6 colours x 2 directions, twins 2k and 2k+1.
    fn grammar() -> (Vec<String>, Vec<[u32; 2]>) {
        let mut texts = Vec::new();
        for family in [
            "move the {} block",
            "lift the {} ball",
            "open the {} box",
            "turn on the {} lamp",
            "push the {} cart",
        ] {
            for colour in ["red", "green", "blue", "yellow", "purple", "orange"] {
                let t = family.replace("{}", colour);
                texts.push(format!("{t} left"));
                texts.push(format!("{t} right"));
            }
        }
        let pairs = (0..30).map(|k| [2 * k, 2 * k + 1]).collect();
        (texts, pairs)
    }

    #[test]
    fn neighbours_fill_batches_with_near_duplicates_and_keep_pairs() {
        let (texts, pairs) = grammar();
        let refs: Vec<&str> = texts.iter().map(|s| s.as_str()).collect();
        let family = |i: u32| i / 12;
        let families = |b: &[u32]| {
            let mut f: Vec<u32> = b.iter().map(|&i| family(i)).collect();
            f.sort_unstable();
            f.dedup();
            f.len()
        };
        let plain =
            Sampler::new(60, 24, 2, SamplingMode::Official, 5).unwrap().with_pairs(pairs.clone()).unwrap();
        let hard = plain.clone().with_neighbours(one_word_neighbours(&refs)).unwrap();
        let (mut plain_families, mut hard_families) = (0, 0);
        for epoch in 0..40 {
            let mut order = hard.epoch_order(epoch);
            assert_eq!(order, hard.epoch_order(epoch), "deterministic");
            let b = batches(&hard, epoch).remove(0);
            for &i in &b {
                assert!(b.contains(&(i ^ 1)), "instruction {i} without its twin in {b:?}");
            }
            hard_families += families(&b);
            plain_families += families(batches(&plain, epoch)[0].as_slice());
            order.sort_unstable();
            assert_eq!(order, (0..60).collect::<Vec<u32>>(), "a permutation");
        }
        // 24 places hold two whole families (12 each) when clustered; shuffled, nearly all five.
        assert_eq!(hard_families, 2 * 40);
        assert!(plain_families > 4 * 40, "{plain_families}");
        // The clusters still move: the first batch's families change between epochs.
        let first = |e| batches(&hard, e)[0].iter().map(|&i| family(i)).min().unwrap();
        assert!((1..40).any(|e| first(e) != first(0)));
    }

    #[test]
    fn bad_neighbours_are_errors() {
        let s = || Sampler::new(4, 2, 2, SamplingMode::Official, 0).unwrap();
        assert!(s().with_neighbours(vec![vec![1]; 3]).is_err());
        assert!(s().with_neighbours(vec![vec![], vec![4], vec![], vec![]]).is_err());
        assert!(s().with_neighbours(vec![vec![1], vec![0], vec![], vec![]]).is_ok());
        assert!(s().with_neighbours(Vec::new()).is_ok());
    }

    #[test]
    fn bad_pairs_are_errors() {
        let s = || Sampler::new(4, 2, 2, SamplingMode::Official, 0).unwrap();
        assert!(s().with_pairs(vec![[0, 4]]).is_err());
        assert!(s().with_pairs(vec![[0, 1], [1, 2]]).is_err());
        assert!(s().with_pairs(vec![[2, 2]]).is_err());
        assert!(s().with_pairs(vec![[0, 1], [2, 3]]).is_ok());
    }
}
