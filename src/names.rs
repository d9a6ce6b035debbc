//! The names of the crate's fieldless option enums (backend, precision, weather, dehazer, ...),
//! written once per enum: `name()`, `Display`, `FromStr` (case-insensitive, with aliases) and,
//! with the `cli` feature, `clap::ValueEnum`, so that `--help`, the parser and the JSON a run
//! writes always agree.

/// Implements the names of a fieldless enum from one table:
/// `named_values!(Type, "what it is", { Variant => "name" | "alias", ... });`
/// An unknown name is an [`crate::Error::InvalidInput`] that lists the accepted ones.
macro_rules! named_values {
    ($ty:ident, $what:literal, { $($variant:ident => $name:literal $(| $alias:literal)*),+ $(,)? }) => {
        impl $ty {
            /// Every value, in the order `--help` lists them.
            pub const VALUES: &'static [$ty] = &[$($ty::$variant),+];

            /// The name used on command lines and in JSON.
            pub fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl std::str::FromStr for $ty {
            type Err = crate::error::Error;

            fn from_str(s: &str) -> crate::error::Result<Self> {
                $(
                    if s.eq_ignore_ascii_case($name) $(|| s.eq_ignore_ascii_case($alias))* {
                        return Ok($ty::$variant);
                    }
                )+
                Err(crate::error::Error::InvalidInput(format!(
                    "unknown {} `{s}`; expected one of {}",
                    $what,
                    [$($name),+].join(", ")
                )))
            }
        }

        #[cfg(feature = "cli")]
        impl clap::ValueEnum for $ty {
            fn value_variants<'a>() -> &'a [Self] {
                Self::VALUES
            }

            fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
                Some(match self {
                    $($ty::$variant => clap::builder::PossibleValue::new($name)$(.alias($alias))*),+
                })
            }
        }
    };
}

#[cfg(test)]
mod tests {
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum Tide {
        Ebb,
        Flood,
    }
    named_values!(Tide, "tide", { Ebb => "ebb", Flood => "flood" | "rising" });

    #[test]
    fn names_parse_case_blind_with_aliases_and_round_trip() {
        for &t in Tide::VALUES {
            assert_eq!(t.name().parse::<Tide>().unwrap(), t);
            assert_eq!(t.to_string(), t.name());
        }
        assert_eq!("RISING".parse::<Tide>().unwrap(), Tide::Flood);
        let err = "slack".parse::<Tide>().unwrap_err().to_string();
        assert!(
            err.contains("tide `slack`") && err.contains("ebb, flood"),
            "{err}"
        );
    }

    #[cfg(feature = "cli")]
    #[test]
    fn clap_lists_the_same_names() {
        use clap::ValueEnum;
        let names: Vec<_> = Tide::value_variants()
            .iter()
            .map(|t| t.to_possible_value().unwrap().get_name().to_string())
            .collect();
        assert_eq!(names, ["ebb", "flood"]);
        assert_eq!(Tide::from_str("rising", true).unwrap(), Tide::Flood);
    }
}
