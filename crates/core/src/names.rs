//! One spelling for each set of names that files and command lines share (the wait strategy,
//! the objective, the solver, the gradient method): [`Named`] lists the values and their names,
//! and parses them. The CLI builds its argument parsers from it (so the core needs no clap), and
//! serde's names are checked against it by test.

/// A closed set of values, each with one name (and perhaps older spellings still accepted).
pub trait Named: Copy + PartialEq + Sized + 'static {
    /// Every value, in the order help texts list them.
    const ALL: &'static [Self];

    /// The name as written in files and on command lines.
    fn name(self) -> &'static str;

    /// Other spellings accepted on input (never written).
    fn aliases(self) -> &'static [&'static str] {
        &[]
    }

    /// The names, comma-separated, for help texts and errors.
    fn names() -> String {
        Self::ALL
            .iter()
            .map(|v| v.name())
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The value named `s` (a name or an alias, exactly); the error lists the names.
    fn parse_name(s: &str) -> Result<Self, String> {
        Self::ALL
            .iter()
            .copied()
            .find(|v| v.name() == s || v.aliases().contains(&s))
            .ok_or_else(|| format!("unknown value `{s}` (expected one of: {})", Self::names()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::Objective;
    use crate::optimiser::SolverKind;
    use crate::scenario::WaitStrategy;
    use crate::sensitivity::GradientMethod;

    /// Every name and alias parses back to its value, serde writes the name and reads every
    /// spelling, and an unknown name is refused with the list.
    fn round_trip<T>()
    where
        T: Named + std::fmt::Debug + serde::Serialize + serde::de::DeserializeOwned,
    {
        for &v in T::ALL {
            assert_eq!(T::parse_name(v.name()), Ok(v));
            assert_eq!(serde_json::to_value(v).unwrap(), v.name());
            for a in std::iter::once(&v.name()).chain(v.aliases()) {
                assert_eq!(T::parse_name(a), Ok(v), "{a}");
                assert_eq!(serde_json::from_value::<T>((*a).into()).unwrap(), v, "{a}");
            }
        }
        let e = T::parse_name("nap").unwrap_err();
        assert!(e.contains("`nap`") && e.contains(&T::names()), "{e}");
    }

    #[test]
    fn every_set_of_names_agrees_with_serde() {
        round_trip::<WaitStrategy>();
        round_trip::<Objective>();
        round_trip::<SolverKind>();
        round_trip::<GradientMethod>();
    }
}
