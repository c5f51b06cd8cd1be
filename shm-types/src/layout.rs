//! Compile-time layout guard.
//!
//! `assert_no_padding!(Type, field_a, field_b, …)` fails to compile unless
//! `size_of::<Type>()` equals the sum of the sizes of the listed fields. Since every field of a
//! message is non-zero-sized, that holds only when every field is listed exactly once *and* the
//! compiler inserted no padding between or after them: any implicit padding (a field added,
//! reordered or retyped without adjusting a `_reserved*` field) breaks the build of every
//! process instead of silently changing the wire format.

/// Size of the field that `_accessor` projects to. Only its type is used; it is never called.
pub(crate) const fn field_size<T, F>(_accessor: fn(&T) -> &F) -> usize {
    core::mem::size_of::<F>()
}

macro_rules! assert_no_padding {
    ($ty:ty, $($field:ident),+ $(,)?) => {
        const _: () = {
            let fields = 0 $(+ $crate::layout::field_size::<$ty, _>(|v: &$ty| &v.$field))+;
            assert!(
                core::mem::size_of::<$ty>() == fields,
                concat!(
                    stringify!($ty),
                    ": size_of differs from the sum of its fields (implicit padding or a field missing from assert_no_padding!)"
                )
            );
            assert!(
                core::mem::size_of::<$ty>() % core::mem::align_of::<$ty>() == 0,
                concat!(stringify!($ty), ": size is not a multiple of its alignment")
            );
        };
    };
}
