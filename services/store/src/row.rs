//! Named rows: `row! { struct … }` declares a struct and reads it from a result row by its
//! fields' names, as `#[derive(sqlx::FromRow)]` would. sqlx's derive is a procedural macro of
//! sqlx's, and building it builds sqlx and SQLite's C a second time, for the compiler.

/// A struct whose fields are read from a row's columns of the same names.
macro_rules! row {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident {
            $($(#[$field_meta:meta])* $field_vis:vis $field:ident : $ty:ty),* $(,)?
        }
    ) => {
        $(#[$meta])*
        $vis struct $name {
            $($(#[$field_meta])* $field_vis $field: $ty),*
        }

        impl<'r> sqlx::FromRow<'r, sqlx::sqlite::SqliteRow> for $name {
            fn from_row(row: &'r sqlx::sqlite::SqliteRow) -> Result<Self, sqlx::Error> {
                use sqlx::Row;
                Ok(Self {
                    $($field: row.try_get(stringify!($field))?),*
                })
            }
        }
    };
}

pub(crate) use row;
