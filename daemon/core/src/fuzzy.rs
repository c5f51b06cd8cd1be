//! Mamdani fuzzy engine of the paper's section 3 (eqs. 13-15, tables 1 and 2).
//!
//! - Universe of every variable (inputs `E`, `Ec`, outputs `U_kp`, `U_kd`): [`UNIVERSE_MIN`,
//!   `UNIVERSE_MAX`] = [-3, 3].
//! - Seven triangular sets ([`Term`]) NB..PB centred on -3..3 with feet at ±1 around the centre
//!   (NB = `tri(-4,-3,-2)`, ..., PB = `tri(2,3,4)`), eq. (13).
//! - Inference: inputs clipped to the universe, AND = min, implication = min (clipping of the
//!   consequent), aggregation = max, defuzzification = centroid over [-3, 3].
//!
//! The centroid is computed **exactly** (up to floating-point rounding): on each unit interval
//! `[j, j+1]` of the output universe only the two sets centred on `j` and `j+1` are non-zero, so the
//! aggregated membership is `μ(t) = max(min(w_j, 1-t), min(w_{j+1}, t))`, `t = u - j`, a piecewise
//! linear function whose kinks are among `{0, 1, 1-w_j, w_{j+1}, 1/2, w_j, 1-w_{j+1}}`. Ordering
//! the pair so that `w_j <= w_{j+1}` (the other case is its mirror image) fixes the order of the
//! kinks in closed form, so no sort is needed; `∫μ` and `∫uμ` are then integrated exactly on every
//! linear piece (trapezoid formulas are exact for linear functions). The unit tests cross-check this
//! against the generic "collect all seven candidates, sort, integrate" construction and against a
//! 10⁶-sample numerical integration.
//!
//! Only the (at most) two non-zero sets of each input fire, i.e. at most four rules per table are
//! evaluated. Nothing here allocates and nothing panics.
//!
//! Non-finite inputs: `NaN` is treated as `0` (the centre of ZO), `±∞` is clipped to `±3`. The
//! outputs are always finite and inside [-3, 3].

/// Lower bound of every fuzzy universe.
pub const UNIVERSE_MIN: f64 = -3.0;
/// Upper bound of every fuzzy universe.
pub const UNIVERSE_MAX: f64 = 3.0;

/// Number of linguistic terms per variable.
pub const N_TERMS: usize = 7;

/// Triangular membership function of eq. (13): 0 for `x <= a`, `(x-a)/(b-a)` on `(a, b]`,
/// `(c-x)/(c-b)` on `(b, c]`, 0 for `x > c`.
///
/// Meant for finite `a < b < c`; the result is always in [0, 1] (a `NaN` `x` or any degenerate
/// parameter combination that would produce `NaN` gives 0).
#[inline]
pub fn tri(x: f64, a: f64, b: f64, c: f64) -> f64 {
    let r = if x > a && x <= b {
        (x - a) / (b - a)
    } else if x > b && x < c {
        (c - x) / (c - b)
    } else {
        0.0
    };
    if r.is_nan() {
        0.0
    } else {
        r.clamp(0.0, 1.0)
    }
}

/// Linguistic term (fuzzy set) of the seven-set partition: negative big .. positive big.
/// (The paper's "ZE" is [`Term::ZO`].)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Term {
    /// Negative big, centre -3.
    NB,
    /// Negative medium, centre -2.
    NM,
    /// Negative small, centre -1.
    NS,
    /// Zero, centre 0.
    ZO,
    /// Positive small, centre 1.
    PS,
    /// Positive medium, centre 2.
    PM,
    /// Positive big, centre 3.
    PB,
}

impl Term {
    /// All terms in universe order (index 0 = NB .. 6 = PB).
    pub const ALL: [Term; N_TERMS] = [
        Term::NB,
        Term::NM,
        Term::NS,
        Term::ZO,
        Term::PS,
        Term::PM,
        Term::PB,
    ];

    /// Position in [`Term::ALL`] (NB = 0 .. PB = 6).
    #[inline]
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Term at `index` (0 = NB .. 6 = PB), `None` beyond.
    #[inline]
    pub const fn from_index(index: usize) -> Option<Term> {
        if index < N_TERMS {
            Some(Self::ALL[index])
        } else {
            None
        }
    }

    /// Peak of the triangle, -3 (NB) .. 3 (PB).
    #[inline]
    pub const fn centre(self) -> f64 {
        self.index() as f64 - 3.0
    }

    /// Membership `tri(x; centre-1, centre, centre+1)` (no clipping of `x`).
    #[inline]
    pub fn membership(self, x: f64) -> f64 {
        let c = self.centre();
        tri(x, c - 1.0, c, c + 1.0)
    }
}

/// A rule table: `table[e][ec]` is the consequent of "if E = e and Ec = ec", rows and columns in
/// [`Term::ALL`] order.
pub type RuleTable = [[Term; N_TERMS]; N_TERMS];

use Term::{NB, NM, NS, PB, PM, PS, ZO};

/// Table 1 of the paper: consequent `U_kp` (ΔKp), rows `E` = NB..PB, columns `Ec` = NB..PB.
pub const KP_RULES: RuleTable = [
    [PB, PB, PM, PM, PS, PM, PB],
    [PB, PB, PM, PM, PS, PM, PM],
    [PM, PM, PS, PS, ZO, PS, PM],
    [NS, NS, NS, NS, NS, NS, NS],
    [PM, PS, ZO, PS, PS, PM, PM],
    [PM, PM, PS, PS, PM, PM, PB],
    [PB, PM, PS, PM, PM, PB, PB],
];

/// Table 2 of the paper: consequent `U_kd` (ΔKd), rows `E` = NB..PB, columns `Ec` = NB..PB.
pub const KD_RULES: RuleTable = [
    [PB, PM, PS, PB, PS, ZO, NB],
    [PB, PB, PM, PS, ZO, NS, NB],
    [PB, PM, PM, PS, ZO, NM, NB],
    [ZO, ZO, ZO, ZO, ZO, ZO, ZO],
    [NB, NM, ZO, PS, PM, PM, PB],
    [NB, NS, ZO, PS, PM, PB, PB],
    [NB, ZO, PS, PM, PS, PM, PB],
];

/// Crisp outputs of one inference, both in the universe [-3, 3].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FuzzyOutput {
    /// Defuzzified `U_kp` (ΔKp = Kkp · U_kp, eq. 15).
    pub u_kp: f64,
    /// Defuzzified `U_kd` (ΔKd = Kkd · U_kd, eq. 15).
    pub u_kd: f64,
}

/// Clips to the universe; `NaN` → 0.
#[inline]
fn clip_universe(x: f64) -> f64 {
    if x.is_nan() {
        0.0
    } else {
        x.clamp(UNIVERSE_MIN, UNIVERSE_MAX)
    }
}

/// Fuzzifies a crisp value: returns `(i, t)` with membership `1-t` in set `i` and `t` in set
/// `i+1`, `i` in 0..=5, `t` in [0, 1]; every other set has membership 0.
#[inline]
fn fuzzify(x: f64) -> (usize, f64) {
    let s = clip_universe(x) - UNIVERSE_MIN; // [0, 6]
    let f = s.floor().min(5.0);
    let t = (s - f).clamp(0.0, 1.0);
    (f as usize, t)
}

/// Mamdani inference with the paper's tables 1 ([`KP_RULES`]) and 2 ([`KD_RULES`]).
///
/// `e`, `ec` are the quantised inputs `E = Ke·e`, `Ec = Kec·ė` (eq. 14); they are clipped to
/// [-3, 3] and `NaN` counts as 0. Outputs are finite and in [-3, 3].
#[inline]
pub fn infer(e: f64, ec: f64) -> FuzzyOutput {
    infer_with(&KP_RULES, &KD_RULES, e, ec)
}

/// Mamdani inference with arbitrary rule tables (same semantics as [`infer`]).
#[inline]
pub fn infer_with(kp_rules: &RuleTable, kd_rules: &RuleTable, e: f64, ec: f64) -> FuzzyOutput {
    let (ie, te) = fuzzify(e);
    let (ic, tc) = fuzzify(ec);
    let me = [1.0 - te, te];
    let mc = [1.0 - tc, tc];
    let mut w_kp = [0.0f64; N_TERMS];
    let mut w_kd = [0.0f64; N_TERMS];
    for (a, &mea) in me.iter().enumerate() {
        if mea <= 0.0 {
            continue;
        }
        let row = ie + a;
        for (b, &mcb) in mc.iter().enumerate() {
            let s = mea.min(mcb);
            if s <= 0.0 {
                continue;
            }
            let col = ic + b;
            let kp = kp_rules[row][col].index();
            let kd = kd_rules[row][col].index();
            if s > w_kp[kp] {
                w_kp[kp] = s;
            }
            if s > w_kd[kd] {
                w_kd[kd] = s;
            }
        }
    }
    FuzzyOutput {
        u_kp: centroid_of(&w_kp),
        u_kd: centroid_of(&w_kd),
    }
}

/// Exact centroid over [-3, 3] of `μ(u) = max_s min(strengths[s], μ_s(u))`, where `strengths[s]`
/// is the firing strength of output set `s` (index as in [`Term::ALL`]).
///
/// Strengths are clipped to [0, 1] (`NaN` → 0). Returns 0 if the total area is 0; otherwise the
/// result is finite and in [-3, 3].
pub fn defuzzify_centroid(strengths: &[f64; N_TERMS]) -> f64 {
    let mut w = [0.0f64; N_TERMS];
    for (dst, &src) in w.iter_mut().zip(strengths.iter()) {
        *dst = if src.is_nan() {
            0.0
        } else {
            src.clamp(0.0, 1.0)
        };
    }
    centroid_of(&w)
}

/// Centroid for strengths already known to be in [0, 1].
///
/// Moments are taken about the centre of the strongest set and, per unit interval, about the
/// interval midpoint with a canonical orientation, so mirror-symmetric aggregates (e.g. a single
/// clipped interior set) give their axis of symmetry bit-exactly.
#[inline]
fn centroid_of(w: &[f64; N_TERMS]) -> f64 {
    let mut best = 0usize;
    for s in 1..N_TERMS {
        if w[s] > w[best] {
            best = s;
        }
    }
    let reference = best as f64 + UNIVERSE_MIN;
    let mut area = 0.0f64;
    let mut moment = 0.0f64;
    for j in 0..N_TERMS - 1 {
        let (wl, wr) = (w[j], w[j + 1]);
        if wl <= 0.0 && wr <= 0.0 {
            continue;
        }
        let (a, m) = unit_interval_integrals(wl, wr);
        // Midpoint of [j-3, j-2] relative to the reference.
        let mid = (j as f64 + UNIVERSE_MIN + 0.5) - reference;
        area += a;
        moment += mid * a + m;
    }
    if area > 0.0 && area.is_finite() && moment.is_finite() {
        (reference + moment / area).clamp(UNIVERSE_MIN, UNIVERSE_MAX)
    } else {
        0.0
    }
}

/// `(∫ μ(s) ds, ∫ s μ(s) ds)` over `s ∈ [-1/2, 1/2]` (the unit interval about its midpoint) for
/// `μ(s) = max(min(wl, 1/2 - s), min(wr, 1/2 + s))`, exactly. Swapping `wl` and `wr` mirrors `μ`,
/// so the pair is evaluated in a canonical order and the moment negated: mirrored inputs give
/// bit-identical area and opposite moment.
#[inline]
fn unit_interval_integrals(wl: f64, wr: f64) -> (f64, f64) {
    if wl > wr {
        let (a, m) = unit_interval_integrals_ordered(wr, wl);
        (a, -m)
    } else {
        unit_interval_integrals_ordered(wl, wr)
    }
}

/// Same for `wl <= wr`. With `t = s + 1/2`, the shape is known in closed form, so the kinks come
/// out already sorted (zero-length pieces contribute nothing):
/// - `wl <= 1/2`: `μ = wl` on `[0, wl]`, `μ = t` on `[wl, wr]`, `μ = wr` on `[wr, 1]`;
/// - `wl > 1/2`: `μ = wl` on `[0, 1-wl]`, `1-t` on `[1-wl, 1/2]`, `t` on `[1/2, wr]`, `wr` on `[wr, 1]`.
#[inline]
fn unit_interval_integrals_ordered(wl: f64, wr: f64) -> (f64, f64) {
    let (s, f) = if wl <= 0.5 {
        (
            [-0.5, wl - 0.5, wl - 0.5, wr - 0.5, 0.5],
            [wl, wl, wl, wr, wr],
        )
    } else {
        ([-0.5, 0.5 - wl, 0.0, wr - 0.5, 0.5], [wl, wl, 0.5, wr, wr])
    };
    let mut area = 0.0f64;
    let mut moment = 0.0f64;
    for p in 0..4 {
        let (a, b, fa, fb) = (s[p], s[p + 1], f[p], f[p + 1]);
        let h = b - a;
        // Linear μ on [a, b]: ∫μ = h(fa+fb)/2, ∫sμ = h(fa(2a+b) + fb(a+2b))/6.
        area += 0.5 * h * (fa + fb);
        moment += h * (fa * (2.0 * a + b) + fb * (a + 2.0 * b)) * (1.0 / 6.0);
    }
    (area, moment)
}

/// Walks an `n × n` grid over [-3, 3]² (row-major: `e` outer, `ec` inner, both ascending) and
/// calls `f(e, ec, u_kp, u_kd)` with the paper's tables. The grid includes both ends; `n == 1`
/// evaluates the single point (0, 0); `n == 0` calls nothing. Not on the hot path (it is still
/// allocation-free). Used by `hiprehab fuzzy surface`.
pub fn surface(n: usize, mut f: impl FnMut(f64, f64, f64, f64)) {
    let coord = |i: usize| -> f64 {
        if n <= 1 {
            0.0
        } else {
            UNIVERSE_MIN + (UNIVERSE_MAX - UNIVERSE_MIN) * (i as f64) / ((n - 1) as f64)
        }
    };
    for i in 0..n {
        let e = coord(i);
        for k in 0..n {
            let ec = coord(k);
            let out = infer(e, ec);
            f(e, ec, out.u_kp, out.u_kd);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Independent reference: all 49 rules from the general `tri`, no clipping shortcut except the
    /// input clip, then a midpoint-rule integration with `n` samples.
    fn brute_force(table: &RuleTable, e: f64, ec: f64, n: usize) -> f64 {
        let e = if e.is_nan() { 0.0 } else { e.clamp(-3.0, 3.0) };
        let ec = if ec.is_nan() {
            0.0
        } else {
            ec.clamp(-3.0, 3.0)
        };
        let mut w = [0.0f64; 7];
        for (i, ti) in Term::ALL.iter().enumerate() {
            for (k, tk) in Term::ALL.iter().enumerate() {
                let s = ti.membership(e).min(tk.membership(ec));
                let c = table[i][k].index();
                w[c] = w[c].max(s);
            }
        }
        brute_centroid(&w, n)
    }

    fn brute_centroid(w: &[f64; 7], n: usize) -> f64 {
        let h = 6.0 / n as f64;
        let (mut a, mut m) = (0.0, 0.0);
        for i in 0..n {
            let u = -3.0 + (i as f64 + 0.5) * h;
            let mut mu = 0.0f64;
            for (s, t) in Term::ALL.iter().enumerate() {
                mu = mu.max(w[s].min(t.membership(u)));
            }
            a += mu * h;
            m += u * mu * h;
        }
        if a > 0.0 {
            m / a
        } else {
            0.0
        }
    }

    /// Generic construction: all kink candidates, sorted, trapezoids; t in [0, 1].
    fn sorted_kinks_integrals(wl: f64, wr: f64) -> (f64, f64) {
        let mu = |t: f64| (1.0 - t).min(wl).max(t.min(wr));
        let mut k = [0.0, 1.0, 1.0 - wl, wr, 0.5, wl, 1.0 - wr];
        k.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let (mut area, mut m) = (0.0, 0.0);
        for p in 0..6 {
            let (a, b) = (k[p], k[p + 1]);
            let (fa, fb) = (mu(a), mu(b));
            area += (b - a) * (fa + fb) / 2.0;
            m += (b - a) * (fa * (2.0 * a + b) + fb * (a + 2.0 * b)) / 6.0;
        }
        (area, m - 0.5 * area) // moment about the interval midpoint
    }

    #[test]
    fn closed_form_interval_matches_sorted_kinks() {
        let mut ws = vec![
            0.0,
            1e-9,
            0.25,
            0.5 - 1e-12,
            0.5,
            0.5 + 1e-12,
            0.75,
            1.0 - 1e-9,
            1.0,
        ];
        for i in 0..=40 {
            ws.push(i as f64 / 40.0 + 0.0031 * (i % 3) as f64);
        }
        for &wl in &ws {
            for &wr in &ws {
                let (wl, wr) = (wl.min(1.0), wr.min(1.0));
                let (a, m) = unit_interval_integrals(wl, wr);
                let (ra, rm) = sorted_kinks_integrals(wl, wr);
                assert!(
                    (a - ra).abs() < 1e-14 && (m - rm).abs() < 1e-14,
                    "({wl},{wr}): ({a},{m}) vs ({ra},{rm})"
                );
            }
        }
    }

    #[test]
    fn tri_matches_eq13() {
        assert_eq!(tri(-1.0, -1.0, 0.0, 1.0), 0.0);
        assert_eq!(tri(-0.5, -1.0, 0.0, 1.0), 0.5);
        assert_eq!(tri(0.0, -1.0, 0.0, 1.0), 1.0);
        assert_eq!(tri(0.25, -1.0, 0.0, 1.0), 0.75);
        assert_eq!(tri(1.0, -1.0, 0.0, 1.0), 0.0);
        assert_eq!(tri(7.0, -1.0, 0.0, 1.0), 0.0);
        // asymmetric triangle
        assert!((tri(1.0, 0.0, 2.0, 6.0) - 0.5).abs() < 1e-15);
        assert!((tri(5.0, 0.0, 2.0, 6.0) - 0.25).abs() < 1e-15);
        assert_eq!(tri(f64::NAN, -1.0, 0.0, 1.0), 0.0);
        assert_eq!(tri(0.0, f64::NEG_INFINITY, 0.0, 1.0), 0.0);
    }

    #[test]
    fn term_helpers() {
        for (i, t) in Term::ALL.iter().enumerate() {
            assert_eq!(t.index(), i);
            assert_eq!(Term::from_index(i), Some(*t));
            assert_eq!(t.centre(), i as f64 - 3.0);
            assert_eq!(t.membership(t.centre()), 1.0);
            assert_eq!(t.membership(t.centre() + 1.0), 0.0);
            assert_eq!(t.membership(t.centre() - 1.0), 0.0);
            assert_eq!(t.membership(t.centre() + 0.5), 0.5);
        }
        assert_eq!(Term::from_index(7), None);
        assert_eq!(Term::NB.membership(-3.5), 0.5);
        assert_eq!(Term::PB.membership(3.5), 0.5);
    }

    #[test]
    fn fuzzify_agrees_with_membership_functions() {
        let mut x = -3.0;
        while x <= 3.0 {
            let (i, t) = fuzzify(x);
            for s in Term::ALL {
                let expect = s.membership(x);
                let got = if s.index() == i {
                    1.0 - t
                } else if s.index() == i + 1 {
                    t
                } else {
                    0.0
                };
                assert!(
                    (got - expect).abs() < 1e-12,
                    "x={x} set {s:?}: {got} vs {expect}"
                );
            }
            x += 0.0137;
        }
    }

    #[test]
    fn zero_inputs_single_rule() {
        let o = infer(0.0, 0.0);
        assert_eq!(o.u_kp, -1.0, "NS fully fired: centroid of tri(-2,-1,0)");
        assert_eq!(o.u_kd, 0.0);
    }

    #[test]
    fn every_grid_point_fires_exactly_its_cell() {
        // At integer inputs exactly one rule fires with strength 1: the output is the centroid of
        // the full consequent triangle inside [-3,3]: its centre, or ±(3 - 1/3) for PB/NB.
        for (i, ti) in Term::ALL.iter().enumerate() {
            for (k, tk) in Term::ALL.iter().enumerate() {
                let o = infer(ti.centre(), tk.centre());
                for (val, table) in [(o.u_kp, &KP_RULES), (o.u_kd, &KD_RULES)] {
                    let c = table[i][k];
                    let expect = match c {
                        Term::NB => -3.0 + 1.0 / 3.0,
                        Term::PB => 3.0 - 1.0 / 3.0,
                        _ => c.centre(),
                    };
                    assert!(
                        (val - expect).abs() < 1e-12,
                        "cell {ti:?},{tk:?}: {val} vs {expect}"
                    );
                }
            }
        }
    }

    #[test]
    fn clipped_single_set_centroid_is_exact() {
        // Only set s fired at height h: symmetric trapezoid → centroid = centre (interior sets);
        // for PB the right half is cut by the universe.
        for h in [0.1, 0.3, 0.5, 0.77, 1.0] {
            for s in 1..6 {
                let mut w = [0.0; 7];
                w[s] = h;
                assert_eq!(defuzzify_centroid(&w), s as f64 - 3.0, "set {s} at {h}");
            }
            let mut w = [0.0; 7];
            w[6] = h;
            // Half trapezoid on [2,3]: rising 2..2+h, flat at h to 3.
            let area = h * h / 2.0 + h * (1.0 - h);
            let moment =
                h * h / 2.0 * (2.0 + 2.0 * h / 3.0) + h * (1.0 - h) * (2.0 + h + 3.0) / 2.0;
            assert!((defuzzify_centroid(&w) - moment / area).abs() < 1e-14);
        }
    }

    #[test]
    fn e_zero_row_is_constant() {
        // Row ZO: all NS for ΔKp, all ZO for ΔKd ⇒ outputs independent of Ec.
        let mut ec = -4.0;
        while ec <= 4.0 {
            let o = infer(0.0, ec);
            assert_eq!(o.u_kp, -1.0, "ec={ec}");
            assert_eq!(o.u_kd, 0.0, "ec={ec}");
            ec += 0.031;
        }
    }

    #[test]
    fn empty_aggregate_returns_zero() {
        assert_eq!(defuzzify_centroid(&[0.0; 7]), 0.0);
        assert_eq!(defuzzify_centroid(&[f64::NAN; 7]), 0.0);
        assert_eq!(defuzzify_centroid(&[-1.0; 7]), 0.0);
    }

    #[test]
    fn non_finite_inputs() {
        assert_eq!(infer(f64::NAN, f64::NAN), infer(0.0, 0.0));
        assert_eq!(infer(f64::INFINITY, f64::NEG_INFINITY), infer(3.0, -3.0));
        assert_eq!(infer(1e300, 2.5), infer(3.0, 2.5));
    }

    #[test]
    fn surface_walks_grid() {
        let mut count = 0usize;
        let mut first = None;
        let mut last = None;
        surface(5, |e, ec, kp, kd| {
            if count == 0 {
                first = Some((e, ec));
            }
            last = Some((e, ec));
            count += 1;
            let o = infer(e, ec);
            assert_eq!((kp, kd), (o.u_kp, o.u_kd));
        });
        assert_eq!(count, 25);
        assert_eq!(first, Some((-3.0, -3.0)));
        assert_eq!(last, Some((3.0, 3.0)));
        let mut n1 = 0;
        surface(1, |e, ec, _, _| {
            assert_eq!((e, ec), (0.0, 0.0));
            n1 += 1;
        });
        assert_eq!(n1, 1);
        surface(0, |_, _, _, _| panic!("n = 0 must not call"));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 16, .. ProptestConfig::default() })]

        #[test]
        fn centroid_matches_brute_force(e in -3.5f64..3.5, ec in -3.5f64..3.5) {
            let o = infer(e, ec);
            let bkp = brute_force(&KP_RULES, e, ec, 1_000_000);
            let bkd = brute_force(&KD_RULES, e, ec, 1_000_000);
            prop_assert!((o.u_kp - bkp).abs() < 1e-6, "kp {} vs {}", o.u_kp, bkp);
            prop_assert!((o.u_kd - bkd).abs() < 1e-6, "kd {} vs {}", o.u_kd, bkd);
        }

        #[test]
        fn arbitrary_strengths_match_brute_force(
            w in proptest::array::uniform7(prop_oneof![Just(0.0f64), 0.0f64..1.0, Just(1.0f64)])
        ) {
            let exact = defuzzify_centroid(&w);
            let brute = brute_centroid(&w, 1_000_000);
            prop_assert!((exact - brute).abs() < 1e-6, "{exact} vs {brute} for {w:?}");
        }

        #[test]
        fn output_always_in_universe(e in proptest::num::f64::ANY, ec in proptest::num::f64::ANY) {
            let o = infer(e, ec);
            prop_assert!(o.u_kp.is_finite() && o.u_kd.is_finite());
            prop_assert!((-3.0..=3.0).contains(&o.u_kp) && (-3.0..=3.0).contains(&o.u_kd));
        }

        #[test]
        fn clipping_outside_universe(e in -1e6f64..1e6, ec in -1e6f64..1e6) {
            prop_assert_eq!(infer(e, ec), infer(e.clamp(-3.0, 3.0), ec.clamp(-3.0, 3.0)));
        }
    }
}
