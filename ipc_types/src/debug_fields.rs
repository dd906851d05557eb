//! [`debug_fields!`](crate::debug_fields): `Debug` for types that hold what should not be
//! printed (OpenCV buffers, megabyte tables, image pixels).

/// `debug_fields!(Type { a, b })` implements `Debug` for `Type` printing only `a` and `b`, then
/// `..` for the rest (`finish_non_exhaustive`).
#[macro_export]
macro_rules! debug_fields {
    ($ty:ident { $($field:ident),* $(,)? }) => {
        impl ::core::fmt::Debug for $ty {
            fn fmt(&self, f: &mut ::core::fmt::Formatter<'_>) -> ::core::fmt::Result {
                f.debug_struct(stringify!($ty))
                    $(.field(stringify!($field), &self.$field))*
                    .finish_non_exhaustive()
            }
        }
    };
}

#[cfg(test)]
mod tests {
    #[allow(dead_code)]
    struct Secret {
        shown: u32,
        hidden: [u8; 4],
    }
    crate::debug_fields!(Secret { shown });

    #[test]
    fn prints_the_named_fields_only() {
        let s = Secret {
            shown: 7,
            hidden: [1, 2, 3, 4],
        };
        assert_eq!(format!("{s:?}"), "Secret { shown: 7, .. }");
    }
}
