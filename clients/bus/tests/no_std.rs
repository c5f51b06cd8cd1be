//! The crate's `no_std` claim, checked: the library is `#![no_std]` outside its unit tests, and
//! nothing it depends on (normal dependencies, resolved for this package alone) is built with a
//! `std` or `alloc` feature. There is no no_std target on this toolchain to build for, so the
//! dependency graph is what is checked (`cargo tree`), with the attribute in the source.

use std::process::Command;

#[test]
fn the_library_is_no_std() {
    let lib = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/src/lib.rs")).unwrap();
    assert!(
        lib.lines()
            .any(|l| l.trim() == "#![cfg_attr(not(test), no_std)]"),
        "src/lib.rs lost #![cfg_attr(not(test), no_std)]"
    );
    assert!(
        !lib.contains("extern crate alloc") && !lib.contains("extern crate std"),
        "src/lib.rs links alloc or std"
    );
}

#[test]
fn no_dependency_is_built_with_std_or_alloc() {
    let out = Command::new(env!("CARGO"))
        .args([
            "tree",
            "--offline",
            "-p",
            "hiprehab-bus",
            "-e",
            "normal,features",
            "--prefix",
            "none",
            "--manifest-path",
        ])
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml"))
        .output()
        .expect("run cargo tree");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("thiserror"),
        "cargo tree printed no dependency:\n{text}"
    );
    let bad: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("feature \"std\"") || l.contains("feature \"alloc\""))
        .collect();
    assert!(
        bad.is_empty(),
        "hiprehab-bus pulls std/alloc through: {bad:?}\n{text}"
    );
}
