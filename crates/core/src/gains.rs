//! The augmented controller's gains `k1…k4` (one value per input each) and their validation.
//!
//! Proposition 1 guarantees closed-loop stability for every gain set with `k1 ≥ 0` (so that
//! `S(x) ⪰ 0`); the other bounds keep `S` well defined and decaying at the origin. A
//! [`Gains`] value can only be built through [`Gains::new`], so holding one is proof of validity.

use std::f64::consts::FRAC_PI_2;

use nalgebra::allocator::Allocator;
use nalgebra::{ArrayStorage, Const, DefaultAllocator, Dim, OVector, SVector, U1};
use serde::{Deserialize, Serialize};

/// Why a gain set was refused. Each variant names the gain, the input index and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GainError {
    /// A gain's list does not have one value per input.
    #[error("gains.{name} has {got} values but the system has {expected} inputs")]
    Length {
        /// The gain (`k1`…`k4`).
        name: &'static str,
        /// The number of inputs `p`.
        expected: usize,
        /// The number of values given.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("gains.{name}[{index}] = {value} is not finite")]
    NonFinite {
        /// The gain (`k1`…`k4`).
        name: &'static str,
        /// The input index.
        index: usize,
        /// The value.
        value: f64,
    },
    /// A value is outside its gain's domain.
    #[error("gains.{name}[{index}] = {value} is outside {bounds}")]
    OutOfRange {
        /// The gain (`k1`…`k4`).
        name: &'static str,
        /// The input index.
        index: usize,
        /// The value.
        value: f64,
        /// The domain, as written in the message (`[0, inf)`, `[0, pi/2]`).
        bounds: &'static str,
    },
}

/// A gain set as written in files and messages: plain lists, not yet validated.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainsTable {
    /// Amplitude `k1` of `S_ii` per input (eq. `TV_opt_ctrl`).
    pub k1: Vec<f64>,
    /// Decay `k2` of `S_ii`'s `e^{−k2/‖x‖}` per input.
    pub k2: Vec<f64>,
    /// Frequency `k3` of `S_ii`'s `sin²(k3‖x‖ + k4)` per input.
    pub k3: Vec<f64>,
    /// Phase `k4` of `S_ii`'s `sin²(k3‖x‖ + k4)` per input, in radians.
    pub k4: Vec<f64>,
}

/// The gain names in paper order, for messages and tables.
pub const GAIN_NAMES: [&str; 4] = ["k1", "k2", "k3", "k4"];

/// `k[j][i]`: gain `k_{j+1}` of input `i`, one vector of `P` values per gain.
pub type GainRows<T, P> = [OVector<T, P>; 4];

/// A validated gain set for `P` inputs: `k[j][i]` is `k_{(j+1)_i}` in the paper's notation
/// (eq. `TV_opt_ctrl`'s `S_ii`), with `k1, k2 ≥ 0` and `k4 ∈ [0, π/2]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Gains<P: Dim>
where
    DefaultAllocator: Allocator<P>,
{
    k: GainRows<f64, P>,
}

impl<P: Dim> Copy for Gains<P>
where
    DefaultAllocator: Allocator<P>,
    OVector<f64, P>: Copy,
{
}

/// Every list has `p` values.
fn check_lengths(p: usize, k: [&[f64]; 4]) -> Result<(), GainError> {
    for (j, src) in k.iter().enumerate() {
        if src.len() != p {
            return Err(GainError::Length {
                name: GAIN_NAMES[j],
                expected: p,
                got: src.len(),
            });
        }
    }
    Ok(())
}

/// `k1_i ≥ 0`, `k2_i ≥ 0`, `k4_i ∈ [0, π/2]`, all finite.
fn check_values(k: [&[f64]; 4]) -> Result<(), GainError> {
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
    Ok(())
}

/// Fixed-size arrays `k[j][i]` as gain rows (tests and benches write gains this way).
pub fn rows<const NU: usize>(k: [[f64; NU]; 4]) -> GainRows<f64, Const<NU>> {
    k.map(SVector::from)
}

/// Gain rows as fixed-size arrays `k[j][i]`.
pub fn arrays<const NU: usize>(k: &GainRows<f64, Const<NU>>) -> [[f64; NU]; 4] {
    std::array::from_fn(|j| std::array::from_fn(|i| k[j][i]))
}

impl<const NU: usize> Gains<Const<NU>> {
    /// Pure LQR: `k1 = 0`, so `S ≡ 0` (`k2 = 1` keeps the set inside the optimiser's default box).
    pub const LQR: Self = Self {
        k: [
            SVector::from_array_storage(ArrayStorage([[0.0; NU]])),
            SVector::from_array_storage(ArrayStorage([[1.0; NU]])),
            SVector::from_array_storage(ArrayStorage([[0.0; NU]])),
            SVector::from_array_storage(ArrayStorage([[0.0; NU]])),
        ],
    };

    /// [`Gains::from_rows`] of fixed-size arrays.
    pub fn new(k: [[f64; NU]; 4]) -> Result<Self, GainError> {
        Self::from_rows(k.map(SVector::from))
    }

    /// [`Gains::from_slices_at`] at this compile-time input count.
    pub fn from_slices(k: [&[f64]; 4]) -> Result<Self, GainError> {
        Self::from_slices_at(Const, k)
    }

    /// [`Gains::from_table_at`] at this compile-time input count.
    pub fn from_table(t: &GainsTable) -> Result<Self, GainError> {
        Self::from_table_at(Const, t)
    }
}

impl<P: Dim> Gains<P>
where
    DefaultAllocator: Allocator<P>,
{
    /// Pure LQR at `p` inputs (see [`Gains::LQR`]).
    pub fn lqr(p: P) -> Self {
        let row = |v: f64| OVector::from_element_generic(p, U1, v);
        Self {
            k: [row(0.0), row(1.0), row(0.0), row(0.0)],
        }
    }

    /// Validates `k1_i ≥ 0`, `k2_i ≥ 0`, `k4_i ∈ [0, π/2]` (closed: optimal gains sit on π/2), all
    /// finite.
    pub fn from_rows(k: GainRows<f64, P>) -> Result<Self, GainError> {
        check_values([0, 1, 2, 3].map(|j| k[j].as_slice()))?;
        Ok(Self { k })
    }

    /// Validates lists of any length (from a file or a message) against `p` inputs.
    pub fn from_slices_at(p: P, k: [&[f64]; 4]) -> Result<Self, GainError> {
        check_lengths(p.value(), k)?;
        Self::from_rows(k.map(|src| OVector::from_column_slice_generic(p, U1, src)))
    }

    /// Validates `k` as [`Gains::from_slices_at`] does and, if valid, copies it into `self`:
    /// a gain message is taken without allocating at any size.
    pub fn copy_from_slices(&mut self, k: [&[f64]; 4]) -> Result<(), GainError> {
        check_lengths(self.p().value(), k)?;
        check_values(k)?;
        for (row, src) in self.k.iter_mut().zip(k) {
            row.as_mut_slice().copy_from_slice(src);
        }
        Ok(())
    }

    /// The validated gains of a table, for `p` inputs.
    pub fn from_table_at(p: P, t: &GainsTable) -> Result<Self, GainError> {
        Self::from_slices_at(p, [&t.k1, &t.k2, &t.k3, &t.k4])
    }

    /// Copies `other` into `self` row by row (the derived `clone_from` would allocate at run-time
    /// sizes). Both have the same input count.
    pub fn copy_from(&mut self, other: &Self) {
        for (row, src) in self.k.iter_mut().zip(&other.k) {
            row.copy_from(src);
        }
    }

    /// The gains as plain lists, for files and messages.
    pub fn to_table(&self) -> GainsTable {
        let v = |j: usize| self.k[j].as_slice().to_vec();
        GainsTable {
            k1: v(0),
            k2: v(1),
            k3: v(2),
            k4: v(3),
        }
    }

    /// `k[j][i]`: gain `k_{j+1}` of input `i`.
    pub fn as_array(&self) -> &GainRows<f64, P> {
        &self.k
    }

    /// The number of inputs.
    pub fn p(&self) -> P {
        self.k[0].shape_generic().0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_the_closed_interval_for_k4() {
        assert!(Gains::<Const<1>>::new([[0.0], [0.0], [-3.0], [FRAC_PI_2]]).is_ok());
        assert!(Gains::<Const<1>>::new([[0.0], [0.0], [0.0], [0.0]]).is_ok());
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
        let err =
            Gains::<Const<2>>::from_slices([&[0.0], &[0.0; 2], &[0.0; 2], &[0.0; 2]]).unwrap_err();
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
        let g = Gains::<Const<2>>::new([[0.5, 0.1], [1.0, 2.0], [1.0, -1.0], [0.5, FRAC_PI_2]])
            .unwrap();
        assert_eq!(Gains::from_table(&g.to_table()).unwrap(), g);
    }
}
