//! The CI variant of the fuzzing (BENCHMARKS.md, "Fuzzing"): the same bodies as the libFuzzer
//! targets (`fuzz/src/checks.rs`, included here), run on every input of the kept corpus
//! (`fuzz/corpus/<target>/`), then on mutations of it and on random bytes for
//! `HIPREHAB_FUZZ_SHORT_S` seconds per target (default 6). No coverage guidance: the long,
//! coverage-guided run is `bench/fuzz.sh`. A failing input is printed as hex, with the seed
//! (`HIPREHAB_FUZZ_SEED` repeats a run).

#[allow(dead_code)]
#[path = "../../fuzz/src/checks.rs"]
mod checks;

use std::time::{Duration, Instant};

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        // xorshift64*
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn mutate(rng: &mut Rng, base: &[u8]) -> Vec<u8> {
    let mut v = base.to_vec();
    for _ in 0..=rng.below(4) {
        match rng.below(6) {
            0 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] = rng.next() as u8;
            }
            2 => {
                let i = rng.below(v.len() + 1);
                v.insert(i, [0u8, 0xff, 0x7f, 0x80][rng.below(4)]);
            }
            3 if !v.is_empty() => {
                let n = rng.below(v.len());
                v.truncate(n);
            }
            4 if !v.is_empty() => {
                // an interesting 8-byte value (a float or integer edge) somewhere
                let edges: [u64; 6] = [
                    f64::NAN.to_bits(),
                    f64::INFINITY.to_bits(),
                    (-0.0f64).to_bits(),
                    u64::MAX,
                    1,
                    0,
                ];
                let i = rng.below(v.len());
                let e = edges[rng.below(edges.len())].to_le_bytes();
                for (k, b) in e.iter().enumerate() {
                    if let Some(x) = v.get_mut(i + k) {
                        *x = *b;
                    }
                }
            }
            _ => v.extend((0..rng.below(16)).map(|_| rng.next() as u8)),
        }
    }
    v
}

fn run_one(name: &str, body: fn(&[u8]), input: &[u8], seed: u64) {
    if let Err(panic) = std::panic::catch_unwind(|| body(input)) {
        let hex: String = input.iter().map(|b| format!("{b:02x}")).collect();
        eprintln!("fuzz target {name} failed (seed {seed}) on input {hex}");
        std::panic::resume_unwind(panic);
    }
}

#[test]
fn every_fuzz_target_on_its_corpus_and_random_inputs() {
    let budget = Duration::from_secs_f64(
        std::env::var("HIPREHAB_FUZZ_SHORT_S")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(6.0),
    );
    let seed = std::env::var("HIPREHAB_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| hiprehab_shm::now_ns() | 1);
    let corpus_root = hiprehab_tests::repo_root().join("fuzz/corpus");
    for (name, body) in checks::TARGETS {
        let dir = corpus_root.join(name);
        let corpus: Vec<Vec<u8>> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("corpus {}: {e}", dir.display()))
            .map(|e| std::fs::read(e.unwrap().path()).unwrap())
            .collect();
        assert!(!corpus.is_empty(), "empty corpus {}", dir.display());
        for input in &corpus {
            run_one(name, body, input, seed);
        }
        let mut rng = Rng(seed);
        let (start, mut n) = (Instant::now(), 0u64);
        while start.elapsed() < budget {
            let input = if rng.below(8) == 0 {
                (0..rng.below(256)).map(|_| rng.next() as u8).collect()
            } else {
                let base = rng.below(corpus.len());
                mutate(&mut rng, &corpus[base])
            };
            run_one(name, body, &input, seed);
            n += 1;
        }
        println!("fuzz_short {name}: {} corpus inputs, {n} mutated/random inputs in {:.1} s, seed {seed}", corpus.len(), start.elapsed().as_secs_f64());
    }
}
