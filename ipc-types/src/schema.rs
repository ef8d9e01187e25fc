//! Field-level description of every message, generated from the struct definitions themselves
//! (so it cannot drift from them): used to write ros2msg schemas for MCAP, to name the Rerun
//! series, and to read fields back by name.

/// What a field holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldKind {
    F64,
    U64,
    I64,
    F64Array(usize),
    U64Array(usize),
    I64Array(usize),
    /// A nested message (the header): its type name in ros2msg and its fields.
    Nested(&'static str, &'static [Field]),
}

impl FieldKind {
    /// Number of 8-byte words the field occupies.
    pub fn words(&self) -> usize {
        match self {
            FieldKind::F64 | FieldKind::U64 | FieldKind::I64 => 1,
            FieldKind::F64Array(n) | FieldKind::U64Array(n) | FieldKind::I64Array(n) => *n,
            FieldKind::Nested(_, f) => f.iter().map(|f| f.kind.words()).sum(),
        }
    }
    /// The ros2msg type of the field.
    pub fn ros_type(&self) -> String {
        match self {
            FieldKind::F64 => "float64".into(),
            FieldKind::U64 => "uint64".into(),
            FieldKind::I64 => "int64".into(),
            FieldKind::F64Array(n) => format!("float64[{n}]"),
            FieldKind::U64Array(n) => format!("uint64[{n}]"),
            FieldKind::I64Array(n) => format!("int64[{n}]"),
            FieldKind::Nested(t, _) => (*t).into(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub kind: FieldKind,
}

/// Implemented for every message by `schema_struct!`.
pub trait Schema {
    /// Fields in declaration (= memory) order.
    const FIELDS: &'static [Field];
    /// ros2msg type name, e.g. `quad_msgs/msg/RawImu`.
    const ROS_NAME: &'static str;
    /// Byte offset of each field of [`Schema::FIELDS`] in the `#[repr(C)]` struct.
    const OFFSETS: &'static [usize];
}

/// Maps a Rust field type to its [`FieldKind`].
pub trait FieldType {
    const KIND: FieldKind;
}
impl FieldType for f64 {
    const KIND: FieldKind = FieldKind::F64;
}
impl FieldType for u64 {
    const KIND: FieldKind = FieldKind::U64;
}
impl FieldType for i64 {
    const KIND: FieldKind = FieldKind::I64;
}
impl<const N: usize> FieldType for [f64; N] {
    const KIND: FieldKind = FieldKind::F64Array(N);
}
impl<const N: usize> FieldType for [u64; N] {
    const KIND: FieldKind = FieldKind::U64Array(N);
}
impl<const N: usize> FieldType for [i64; N] {
    const KIND: FieldKind = FieldKind::I64Array(N);
}

/// Defines a message struct and its [`Schema`] from one definition.
#[macro_export]
macro_rules! schema_struct {
    (
        $(#[$m:meta])*
        pub struct $name:ident {
            $( $(#[$fm:meta])* pub $f:ident : $t:ty ),* $(,)?
        }
    ) => {
        $(#[$m])*
        pub struct $name {
            $( $(#[$fm])* pub $f : $t ),*
        }
        impl $crate::schema::Schema for $name {
            const FIELDS: &'static [$crate::schema::Field] = &[
                $( $crate::schema::Field { name: stringify!($f), kind: <$t as $crate::schema::FieldType>::KIND } ),*
            ];
            const ROS_NAME: &'static str = concat!("quad_msgs/msg/", stringify!($name));
            const OFFSETS: &'static [usize] = &[ $( ::core::mem::offset_of!($name, $f) ),* ];
        }
        impl $crate::schema::FieldType for $name {
            const KIND: $crate::schema::FieldKind =
                $crate::schema::FieldKind::Nested(concat!("quad_msgs/", stringify!($name)), <$name as $crate::schema::Schema>::FIELDS);
        }
    };
}

const SEPARATOR: &str =
    "================================================================================";

/// The ros2msg schema text of a message, with its nested dependencies after `====` lines.
pub fn ros2msg<T: Schema>() -> String {
    let mut text = String::new();
    let mut deps: Vec<(&'static str, &'static [Field])> = Vec::new();
    write_fields(T::FIELDS, &mut text, &mut deps);
    let mut i = 0;
    while i < deps.len() {
        let (name, fields) = deps[i];
        text.push_str(SEPARATOR);
        text.push('\n');
        text.push_str(&format!("MSG: {name}\n"));
        let mut more = Vec::new();
        write_fields(fields, &mut text, &mut more);
        for d in more {
            if !deps.iter().any(|(n, _)| *n == d.0) {
                deps.push(d);
            }
        }
        i += 1;
    }
    text
}

fn write_fields(
    fields: &'static [Field],
    text: &mut String,
    deps: &mut Vec<(&'static str, &'static [Field])>,
) {
    for f in fields {
        text.push_str(&format!("{} {}\n", f.kind.ros_type(), f.name));
        if let FieldKind::Nested(n, sub) = f.kind {
            if !deps.iter().any(|(d, _)| *d == n) {
                deps.push((n, sub));
            }
        }
    }
}

/// Flattens a message's fields into (dotted name, kind of scalar, word index) for every 8-byte
/// word, e.g. `header.tick`, `gyro_dps.1`.
pub fn flat_fields<T: Schema>() -> Vec<(String, FieldKind, usize)> {
    let mut out = Vec::new();
    flatten(T::FIELDS, "", &mut out);
    out
}

fn flatten(fields: &'static [Field], prefix: &str, out: &mut Vec<(String, FieldKind, usize)>) {
    for f in fields {
        let name = if prefix.is_empty() {
            f.name.to_string()
        } else {
            format!("{prefix}.{}", f.name)
        };
        match f.kind {
            FieldKind::F64 | FieldKind::U64 | FieldKind::I64 => {
                let i = out.len();
                out.push((name, f.kind, i));
            }
            FieldKind::F64Array(n) | FieldKind::U64Array(n) | FieldKind::I64Array(n) => {
                let scalar = match f.kind {
                    FieldKind::F64Array(_) => FieldKind::F64,
                    FieldKind::U64Array(_) => FieldKind::U64,
                    _ => FieldKind::I64,
                };
                for k in 0..n {
                    let i = out.len();
                    out.push((format!("{name}.{k}"), scalar, i));
                }
            }
            FieldKind::Nested(_, sub) => flatten(sub, &name, out),
        }
    }
}
