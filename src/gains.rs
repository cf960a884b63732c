//! The augmented controller's gains `k1…k4` (one value per input each) and their validation.
//!
//! Proposition 1 guarantees closed-loop stability for every gain set with `k1 ≥ 0` (so that
//! `S(x) ⪰ 0`); the other bounds keep `S` well defined and decaying at the origin. A
//! [`Gains`] value can only be built through [`Gains::new`], so holding one is proof of validity.

use std::f64::consts::FRAC_PI_2;

use serde::{Deserialize, Serialize};

/// Why a gain set was refused. Each variant names the gain, the input index and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GainError {
    #[error("gains.{name} has {got} values but the system has {expected} inputs")]
    Length {
        name: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("gains.{name}[{index}] = {value} is not finite")]
    NonFinite {
        name: &'static str,
        index: usize,
        value: f64,
    },
    #[error("gains.{name}[{index}] = {value} is outside {bounds}")]
    OutOfRange {
        name: &'static str,
        index: usize,
        value: f64,
        bounds: &'static str,
    },
}

/// A gain set as written in files and messages: plain lists, not yet validated.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainsTable {
    pub k1: Vec<f64>,
    pub k2: Vec<f64>,
    pub k3: Vec<f64>,
    pub k4: Vec<f64>,
}

/// The gain names in paper order, for messages and tables.
pub const GAIN_NAMES: [&str; 4] = ["k1", "k2", "k3", "k4"];

/// A validated gain set for `P` inputs: `k[j][i]` is `k_{(j+1)_i}` in the paper's notation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains<const NU: usize> {
    k: [[f64; NU]; 4],
}

impl<const NU: usize> Gains<NU> {
    /// Pure LQR: `k1 = 0`, so `S ≡ 0` (`k2 = 1` keeps the set inside the optimiser's default box).
    pub const LQR: Self = Self {
        k: [[0.0; NU], [1.0; NU], [0.0; NU], [0.0; NU]],
    };

    /// Validates `k1_i ≥ 0`, `k2_i ≥ 0`, `k4_i ∈ [0, π/2]` (closed: optimal gains sit on π/2), all
    /// finite.
    pub fn new(k: [[f64; NU]; 4]) -> Result<Self, GainError> {
        for (j, row) in k.iter().enumerate() {
            for (index, &value) in row.iter().enumerate() {
                let name = GAIN_NAMES[j];
                if !value.is_finite() {
                    return Err(GainError::NonFinite { name, index, value });
                }
                let bounds = match j {
                    0 | 1 if value < 0.0 => Some("[0, inf)"),
                    3 if !(0.0..=FRAC_PI_2).contains(&value) => Some("[0, pi/2]"),
                    _ => None,
                };
                if let Some(bounds) = bounds {
                    return Err(GainError::OutOfRange {
                        name,
                        index,
                        value,
                        bounds,
                    });
                }
            }
        }
        Ok(Self { k })
    }

    /// Validates lists of any length (from a file or a message) against `P` inputs.
    pub fn from_slices(k: [&[f64]; 4]) -> Result<Self, GainError> {
        let mut out = [[0.0; NU]; 4];
        for (j, src) in k.iter().enumerate() {
            if src.len() != NU {
                return Err(GainError::Length {
                    name: GAIN_NAMES[j],
                    expected: NU,
                    got: src.len(),
                });
            }
            out[j].copy_from_slice(src);
        }
        Self::new(out)
    }

    pub fn from_table(t: &GainsTable) -> Result<Self, GainError> {
        Self::from_slices([&t.k1, &t.k2, &t.k3, &t.k4])
    }

    pub fn to_table(&self) -> GainsTable {
        GainsTable {
            k1: self.k[0].to_vec(),
            k2: self.k[1].to_vec(),
            k3: self.k[2].to_vec(),
            k4: self.k[3].to_vec(),
        }
    }

    /// `k[j][i]`: gain `k_{j+1}` of input `i`.
    pub fn as_array(&self) -> &[[f64; NU]; 4] {
        &self.k
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_the_closed_interval_for_k4() {
        assert!(Gains::<1>::new([[0.0], [0.0], [-3.0], [FRAC_PI_2]]).is_ok());
        assert!(Gains::<1>::new([[0.0], [0.0], [0.0], [0.0]]).is_ok());
    }

    #[test]
    fn rejects_each_bad_value_with_its_name() {
        let cases: [([[f64; 2]; 4], &str); 5] = [
            ([[-0.1, 0.0], [0.0; 2], [0.0; 2], [0.0; 2]], "gains.k1[0]"),
            ([[0.0; 2], [0.0, -1.0], [0.0; 2], [0.0; 2]], "gains.k2[1]"),
            (
                [[0.0; 2], [0.0; 2], [f64::NAN, 0.0], [0.0; 2]],
                "gains.k3[0]",
            ),
            ([[0.0; 2], [0.0; 2], [0.0; 2], [0.0, 1.6]], "gains.k4[1]"),
            ([[0.0; 2], [0.0; 2], [0.0; 2], [-1e-9, 0.0]], "gains.k4[0]"),
        ];
        for (k, name) in cases {
            let msg = Gains::new(k).unwrap_err().to_string();
            assert!(msg.starts_with(name), "{msg}");
        }
    }

    #[test]
    fn rejects_wrong_length() {
        let err = Gains::<2>::from_slices([&[0.0], &[0.0; 2], &[0.0; 2], &[0.0; 2]]).unwrap_err();
        assert_eq!(
            err,
            GainError::Length {
                name: "k1",
                expected: 2,
                got: 1
            }
        );
    }

    #[test]
    fn table_round_trip() {
        let g = Gains::<2>::new([[0.5, 0.1], [1.0, 2.0], [1.0, -1.0], [0.5, FRAC_PI_2]]).unwrap();
        assert_eq!(Gains::from_table(&g.to_table()).unwrap(), g);
    }
}
