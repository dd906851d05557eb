//! Wire layouts as data, and the layout fingerprint in every message's iceoryx2 type name.
//!
//! Each message type states its fields once, with [`crate::wire_layout!`]; from the Rust type itself
//! (`offset_of!`, `size_of`, the field types) the macro builds a [`Layout`] at compile time and
//! refuses to compile if the listed fields do not tile the struct exactly (a field left out,
//! padding, a wrong order). From the layout, again at compile time, comes the iceoryx2 type
//! name `<name>.v<version>.<fingerprint>` (e.g. `vservo::PoseCommand.v1.0f3c…`), where the
//! fingerprint is a 64-bit FNV-1a hash of the layout's canonical description
//! ([`Layout::canonical`]): the struct's size and alignment, and every field's name, type
//! and offset. iceoryx2 opens a service only for the same type name, size and alignment, so
//! a peer whose layout differs in any of these, e.g. two fields of one type swapped, is
//! refused at open instead of misreading bytes. The version is for changes of meaning with
//! an unchanged layout (units, semantics); a layout change changes the name by itself.
//!
//! The same data generates the byte-offset tables of docs/INTERFACE.md, the C header
//! `ipc_types/include/vservo.h` and the Python ctypes structs of `examples/python/`; a test
//! fails when any of them disagrees with the types.
//!
//! A new message: a `#[repr(C)]`, `Pod` struct (not deriving `ZeroCopySend`), one
//! `wire_layout!` line naming its fields, its layout in [`crate::msg::LAYOUTS`], its stream in
//! `crate::interface`'s `streams!` list, and an empty `<!-- generated: layout Name -->` block
//! in docs/INTERFACE.md; `VSERVO_BLESS=1 cargo test -p ipc_types --test interface` then
//! writes the tables, the header and the Python structs (fill in the meanings).

/// Most array dimensions a field may have (`[[f64; 2]; N]` has two).
pub const MAX_RANK: usize = 3;

/// A primitive wire type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prim {
    U8,
    U16,
    U32,
    U64,
    I32,
    I64,
    F32,
    F64,
}

impl Prim {
    /// The Rust spelling, used in the canonical description (`u64`, `f64`, …).
    pub const fn name(self) -> &'static str {
        match self {
            Self::U8 => "u8",
            Self::U16 => "u16",
            Self::U32 => "u32",
            Self::U64 => "u64",
            Self::I32 => "i32",
            Self::I64 => "i64",
            Self::F32 => "f32",
            Self::F64 => "f64",
        }
    }

    pub const fn size(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::U16 => 2,
            Self::U32 | Self::I32 | Self::F32 => 4,
            Self::U64 | Self::I64 | Self::F64 => 8,
        }
    }

    /// The C spelling (`<stdint.h>`).
    pub const fn c_name(self) -> &'static str {
        match self {
            Self::U8 => "uint8_t",
            Self::U16 => "uint16_t",
            Self::U32 => "uint32_t",
            Self::U64 => "uint64_t",
            Self::I32 => "int32_t",
            Self::I64 => "int64_t",
            Self::F32 => "float",
            Self::F64 => "double",
        }
    }

    /// The Python `ctypes` spelling.
    pub const fn ctypes_name(self) -> &'static str {
        match self {
            Self::U8 => "ctypes.c_uint8",
            Self::U16 => "ctypes.c_uint16",
            Self::U32 => "ctypes.c_uint32",
            Self::U64 => "ctypes.c_uint64",
            Self::I32 => "ctypes.c_int32",
            Self::I64 => "ctypes.c_int64",
            Self::F32 => "ctypes.c_float",
            Self::F64 => "ctypes.c_double",
        }
    }
}

/// What an array's elements (or a scalar field) are: a primitive or another message layout.
#[derive(Debug, Clone, Copy)]
pub enum Base {
    Prim(Prim),
    Record(&'static Layout),
}

impl Base {
    pub const fn size(self) -> usize {
        match self {
            Self::Prim(p) => p.size(),
            Self::Record(l) => l.size,
        }
    }
}

/// A field's type: a base, possibly in (nested) arrays, outermost dimension first as in C
/// (`[[f64; 2]; 8]` is `f64[8][2]`).
#[derive(Debug, Clone, Copy)]
pub struct Ty {
    pub base: Base,
    pub dims: [usize; MAX_RANK],
    pub rank: usize,
}

impl Ty {
    pub const fn prim(p: Prim) -> Self {
        Self {
            base: Base::Prim(p),
            dims: [0; MAX_RANK],
            rank: 0,
        }
    }

    pub const fn record(l: &'static Layout) -> Self {
        Self {
            base: Base::Record(l),
            dims: [0; MAX_RANK],
            rank: 0,
        }
    }

    /// This type as the element of an array of `n`.
    #[must_use]
    pub const fn array(self, n: usize) -> Self {
        assert!(
            self.rank < MAX_RANK,
            "too many array dimensions for a wire type"
        );
        let mut dims = [0; MAX_RANK];
        dims[0] = n;
        let mut i = 0;
        while i < self.rank {
            dims[i + 1] = self.dims[i];
            i += 1;
        }
        Self {
            base: self.base,
            dims,
            rank: self.rank + 1,
        }
    }

    /// The array dimensions, outermost first.
    pub fn dims(&self) -> &[usize] {
        &self.dims[..self.rank]
    }

    pub const fn size(&self) -> usize {
        let mut n = self.base.size();
        let mut i = 0;
        while i < self.rank {
            n *= self.dims[i];
            i += 1;
        }
        n
    }
}

/// A type that may be a field of a wire message.
pub trait Wire: Sized {
    const TY: Ty;
}

macro_rules! prim_wire {
    ($($t:ty => $p:ident),+) => { $(impl Wire for $t { const TY: Ty = Ty::prim(Prim::$p); })+ };
}
prim_wire!(u8 => U8, u16 => U16, u32 => U32, u64 => U64, i32 => I32, i64 => I64, f32 => F32,
    f64 => F64);

impl<T: Wire, const N: usize> Wire for [T; N] {
    const TY: Ty = T::TY.array(N);
}

/// A message type (or a struct inside one) with a stated layout; implemented by
/// [`crate::wire_layout!`].
pub trait WireRecord: Wire {
    const LAYOUT: Layout;
}

/// One field of a layout.
#[derive(Debug, Clone, Copy)]
pub struct Field {
    pub name: &'static str,
    pub ty: Ty,
    /// Byte offset from the start of the struct (`offset_of!`).
    pub offset: usize,
}

/// A struct's wire layout.
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    /// The type name without version and fingerprint, e.g. `vservo::PoseCommand`.
    pub name: &'static str,
    /// Raised on a change of meaning that leaves the layout as it is.
    pub version: u32,
    pub size: usize,
    pub align: usize,
    /// In offset order.
    pub fields: &'static [Field],
}

/// The type of field `f` of `S`, read off an accessor: the field's declared type, never a
/// restatement of it. Checks the [`Wire`] description's size against the real one.
pub const fn ty_of<S, T: Wire>(_field: fn(&S) -> &T) -> Ty {
    let ty = T::TY;
    assert!(
        ty.size() == size_of::<T>(),
        "a Wire description's size differs from the type's"
    );
    ty
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// Incremental FNV-1a 64: hashing the pieces of a text one after the other is hashing the text.
#[derive(Clone, Copy)]
struct Fnv(u64);

impl Fnv {
    const fn bytes(self, b: &[u8]) -> Self {
        let mut h = self.0;
        let mut i = 0;
        while i < b.len() {
            h ^= b[i] as u64;
            h = h.wrapping_mul(FNV_PRIME);
            i += 1;
        }
        Self(h)
    }

    const fn str(self, s: &str) -> Self {
        self.bytes(s.as_bytes())
    }

    const fn dec(self, v: usize) -> Self {
        let mut buf = [0u8; 20];
        let n = write_dec(&mut buf, 0, v);
        let (digits, _) = buf.split_at(n);
        self.bytes(digits)
    }

    const fn hex(self, v: u64) -> Self {
        let mut buf = [0u8; 16];
        write_hex(&mut buf, 0, v);
        self.bytes(&buf)
    }
}

/// Writes `v` in decimal at `buf[at..]`, returns the end.
const fn write_dec(buf: &mut [u8], at: usize, v: usize) -> usize {
    let n = dec_len(v);
    let mut i = n;
    let mut v = v;
    while i > 0 {
        i -= 1;
        buf[at + i] = b'0' + (v % 10) as u8;
        v /= 10;
    }
    at + n
}

const fn dec_len(v: usize) -> usize {
    let mut n = 1;
    let mut v = v / 10;
    while v > 0 {
        n += 1;
        v /= 10;
    }
    n
}

/// Writes `v` as 16 lower-case hex digits at `buf[at..]`, returns the end.
const fn write_hex(buf: &mut [u8], at: usize, v: u64) -> usize {
    let mut i = 0;
    while i < 16 {
        let nibble = ((v >> (60 - 4 * i)) & 0xf) as u8;
        buf[at + i] = if nibble < 10 {
            b'0' + nibble
        } else {
            b'a' + nibble - 10
        };
        i += 1;
    }
    at + 16
}

const fn write_str(buf: &mut [u8], at: usize, s: &str) -> usize {
    let b = s.as_bytes();
    let mut i = 0;
    while i < b.len() {
        buf[at + i] = b[i];
        i += 1;
    }
    at + b.len()
}

impl Layout {
    /// The 64-bit FNV-1a hash of [`Layout::canonical`], computed at compile time.
    pub const fn fingerprint(&self) -> u64 {
        let mut h = Fnv(FNV_OFFSET)
            .dec(self.size)
            .str("/")
            .dec(self.align)
            .str("|");
        let mut i = 0;
        while i < self.fields.len() {
            let f = &self.fields[i];
            h = h.str(f.name).str(":");
            h = match f.ty.base {
                Base::Prim(p) => h.str(p.name()),
                Base::Record(l) => h
                    .str(l.name)
                    .str(".v")
                    .dec(l.version as usize)
                    .str(".")
                    .hex(l.fingerprint()),
            };
            let mut d = 0;
            while d < f.ty.rank {
                h = h.str("[").dec(f.ty.dims[d]).str("]");
                d += 1;
            }
            h = h.str("@").dec(f.offset).str(";");
            i += 1;
        }
        h.0
    }

    /// What the fingerprint hashes: `<size>/<align>|` then `<field>:<type>@<offset>;` per
    /// field in offset order, where `<type>` is the primitive's Rust name (`u64`, `f64`) or a
    /// nested struct's full type name, followed by the array dimensions outermost first
    /// (`f64[8][2]`). E.g. `16/8|seq:u64@0;stamp_ns:u64@8;`.
    pub fn canonical(&self) -> String {
        use std::fmt::Write as _;
        let mut s = format!("{}/{}|", self.size, self.align);
        for f in self.fields {
            let _ = write!(s, "{}:{}", f.name, type_text(&f.ty));
            for d in f.ty.dims() {
                let _ = write!(s, "[{d}]");
            }
            let _ = write!(s, "@{};", f.offset);
        }
        s
    }

    /// Length of [`Layout::type_name`].
    pub const fn type_name_len(&self) -> usize {
        self.name.len() + 2 + dec_len(self.version as usize) + 1 + 16
    }

    /// `<name>.v<version>.<fingerprint as 16 hex digits>` as bytes; `N` must be
    /// [`Layout::type_name_len`].
    pub const fn type_name_bytes<const N: usize>(&self) -> [u8; N] {
        assert!(
            N == self.type_name_len(),
            "type name buffer of the wrong length"
        );
        let mut buf = [0u8; N];
        let mut at = write_str(&mut buf, 0, self.name);
        at = write_str(&mut buf, at, ".v");
        at = write_dec(&mut buf, at, self.version as usize);
        at = write_str(&mut buf, at, ".");
        write_hex(&mut buf, at, self.fingerprint());
        buf
    }

    /// The full type name, as iceoryx2 sees it.
    pub fn type_name(&self) -> String {
        format!(
            "{}.v{}.{:016x}",
            self.name,
            self.version,
            self.fingerprint()
        )
    }

    /// True if the fields, in the order given, follow each other without gaps from offset 0
    /// to the struct's size: every byte belongs to exactly one listed field.
    pub const fn is_tiled(&self) -> bool {
        let mut end = 0;
        let mut i = 0;
        while i < self.fields.len() {
            let f = &self.fields[i];
            if f.offset != end {
                return false;
            }
            end = f.offset + f.ty.size();
            i += 1;
        }
        end == self.size && self.size.is_multiple_of(self.align)
    }
}

/// A base type's name in the canonical description (and the docs).
pub fn type_text(ty: &Ty) -> String {
    match ty.base {
        Base::Prim(p) => p.name().to_owned(),
        Base::Record(l) => l.type_name(),
    }
}

/// `bytes` as text, at compile time (the type name is ASCII by construction).
pub const fn ascii(bytes: &[u8]) -> &str {
    match core::str::from_utf8(bytes) {
        Ok(s) => s,
        Err(_) => panic!("a type name is ASCII"),
    }
}

/// Something that can be a `Pod` iceoryx2 payload: used by [`crate::wire_layout!`] to check it.
pub const fn assert_pod<T: bytemuck::Pod>() {}

/// States the layout of a `#[repr(C)]`, `Pod` struct whose fields are all [`Wire`], and gives
/// it its iceoryx2 type name `<name>.v<version>.<fingerprint>` (the struct must not derive
/// `ZeroCopySend`: this implements it). List every field in declaration order:
///
/// ```text
/// wire_layout!(PoseCommand, "vservo::PoseCommand", 1, { header, session_ns, … });
/// ```
///
/// Compilation fails if the fields do not cover the struct exactly, in order.
#[macro_export]
macro_rules! wire_layout {
    ($ty:ident, $name:literal, $version:literal, { $($field:ident),+ $(,)? }) => {
        impl $crate::layout::Wire for $ty {
            const TY: $crate::layout::Ty =
                $crate::layout::Ty::record(&<$ty as $crate::layout::WireRecord>::LAYOUT);
        }
        impl $crate::layout::WireRecord for $ty {
            const LAYOUT: $crate::layout::Layout = $crate::layout::Layout {
                name: $name,
                version: $version,
                size: ::core::mem::size_of::<$ty>(),
                align: ::core::mem::align_of::<$ty>(),
                fields: &[$($crate::layout::Field {
                    name: stringify!($field),
                    ty: {
                        #[allow(clippy::used_underscore_binding)] // `_pad` is a field too
                        $crate::layout::ty_of(|s: &$ty| &s.$field)
                    },
                    offset: ::core::mem::offset_of!($ty, $field),
                }),+],
            };
        }
        const _: () = {
            $crate::layout::assert_pod::<$ty>();
            const LAYOUT: $crate::layout::Layout =
                <$ty as $crate::layout::WireRecord>::LAYOUT;
            assert!(
                LAYOUT.is_tiled(),
                concat!("the fields listed for ", stringify!($ty),
                    " do not cover it exactly, in declaration order")
            );
            const LEN: usize = LAYOUT.type_name_len();
            const BYTES: [u8; LEN] = LAYOUT.type_name_bytes::<LEN>();
            const NAME: &str = $crate::layout::ascii(&BYTES);
            // SAFETY: the type is `Pod` (checked above: plain bytes, no pointers or
            // references) and `#[repr(C)]` with every byte in a listed field (checked above),
            // so it is self-contained and position-independent in shared memory.
            unsafe impl $crate::iceoryx2::prelude::ZeroCopySend for $ty {
                unsafe fn type_name() -> &'static str {
                    NAME
                }
            }
        };
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv_matches_the_reference_vectors() {
        // From the FNV reference (draft-eastlake-fnv): "" and "a".
        assert_eq!(Fnv(FNV_OFFSET).str("").0, 0xcbf2_9ce4_8422_2325);
        assert_eq!(Fnv(FNV_OFFSET).str("a").0, 0xaf63_dc4c_8601_ec8c);
        assert_eq!(Fnv(FNV_OFFSET).str("foobar").0, 0x8594_4171_f739_67e8);
    }

    #[test]
    fn arrays_nest_outermost_first() {
        let t = <[[f64; 2]; 8] as Wire>::TY;
        assert_eq!(t.dims(), &[8, 2]);
        assert_eq!(t.size(), 128);
    }

    #[test]
    fn decimal_and_hex_writers() {
        let mut b = [0u8; 24];
        let n = write_dec(&mut b, 0, 600);
        assert_eq!(&b[..n], b"600");
        let n = write_dec(&mut b, 0, 0);
        assert_eq!(&b[..n], b"0");
        write_hex(&mut b, 0, 0x0123_4567_89ab_cdef);
        assert_eq!(&b[..16], b"0123456789abcdef");
    }
}
