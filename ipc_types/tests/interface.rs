//! The binary interface's documents agree with the types: docs/INTERFACE.md's byte-offset
//! tables, enumerations and iceoryx2 service settings, the C header and the Python ctypes
//! structs are rendered from the layout data (`ipc_types::interface`) and must equal the
//! checked-in files (`VSERVO_BLESS=1 cargo test -p ipc_types --test interface` rewrites them);
//! the C header compiles with the system C and C++ compilers, whose static assertions check
//! every offset and size against the compilers' own layout.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::path::{Path, PathBuf};
use std::process::Command;

use ipc_types::interface;
use ipc_types::ipc::IpcSettings;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace holds ipc_types")
        .to_path_buf()
}

/// Compares `path` with `expected`; with VSERVO_BLESS=1 writes it instead.
fn check_file(path: &Path, expected: &str) {
    let current = std::fs::read_to_string(path).unwrap_or_default();
    if current == expected {
        return;
    }
    if std::env::var_os("VSERVO_BLESS").is_some_and(|v| v == "1") {
        std::fs::create_dir_all(path.parent().expect("a parent")).expect("dir");
        std::fs::write(path, expected).expect("writing the blessed file");
        return;
    }
    let first = current
        .lines()
        .zip(expected.lines())
        .position(|(a, b)| a != b)
        .unwrap_or_else(|| current.lines().count().min(expected.lines().count()));
    panic!(
        "{} differs from the types at line {} (expected {:?}); rerun with VSERVO_BLESS=1 to \
         rewrite it",
        path.display(),
        first + 1,
        expected.lines().nth(first)
    );
}

#[test]
fn the_c_header_is_generated_from_the_types() {
    check_file(
        &workspace().join("ipc_types/include/vservo.h"),
        &interface::c_header(),
    );
}

#[test]
fn the_python_structs_are_generated_from_the_types() {
    check_file(
        &workspace().join("examples/python/vservo_msgs.py"),
        &interface::python_module(),
    );
}

#[test]
fn interface_md_tables_and_service_settings_are_those_of_the_types() {
    let settings = IpcSettings::scratch("iface");
    let dir = settings.root();
    let _ = std::fs::remove_dir_all(&dir);
    let read = interface::read_service_settings(&settings).expect("services");
    std::fs::remove_dir_all(&dir).ok();
    let path = workspace().join("docs/INTERFACE.md");
    let doc = std::fs::read_to_string(&path).expect("docs/INTERFACE.md");
    let rendered = interface::render_doc(&doc, &interface::services_table(&read));
    // First the comparison (or, blessing, the rewrite: a new message's table then appears
    // with empty meanings to fill in), then the completeness checks.
    check_file(&path, &rendered);
    // Every generated block is present, and every field has a meaning.
    for l in ipc_types::msg::LAYOUTS {
        let (begin, _) = interface::markers(&format!("layout {}", interface::short_name(l)));
        assert!(
            rendered.contains(&begin),
            "no {begin} in {}",
            path.display()
        );
        for f in l.fields {
            let row_prefix = format!("| {} | {} | `{}` |", f.offset, f.ty.size(), f.name);
            let row = rendered
                .lines()
                .find(|r| r.starts_with(&row_prefix))
                .expect("a row per field");
            assert!(
                !row.ends_with("|  |"),
                "{}.{} has no meaning in {}",
                l.name,
                f.name,
                path.display()
            );
        }
    }
    for block in ["services", "enums"] {
        assert!(rendered.contains(&interface::markers(block).0), "{block}");
    }
}

fn compile(compiler: &str, args: &[&str], source: &Path) {
    let out = std::env::temp_dir().join(format!("vservo-h-{}-{compiler}.o", std::process::id()));
    let include = workspace().join("ipc_types/include");
    let status = Command::new(compiler)
        .args(args)
        .arg("-I")
        .arg(&include)
        .arg("-c")
        .arg(source)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap_or_else(|e| panic!("running {compiler}: {e}"));
    std::fs::remove_file(&out).ok();
    assert!(
        status.status.success(),
        "{compiler} {args:?} rejected vservo.h:\n{}",
        String::from_utf8_lossy(&status.stderr)
    );
}

#[test]
fn the_c_header_compiles_and_its_static_assertions_hold_in_c_and_cpp() {
    let dir = std::env::temp_dir().join(format!("vservo-hc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let c = dir.join("check.c");
    std::fs::write(
        &c,
        "#include \"vservo.h\"\nstatic vservo_FeatureFrame frame;\n\
         int vservo_check(void) { return (int)sizeof frame.normalized + VSERVO_MAX_POINTS; }\n",
    )
    .expect("c source");
    compile(
        "cc",
        &["-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic"],
        &c,
    );
    let cpp = dir.join("check.cpp");
    std::fs::copy(&c, &cpp).expect("c++ source");
    compile(
        "c++",
        &["-std=c++11", "-Wall", "-Wextra", "-Werror", "-pedantic"],
        &cpp,
    );
    // The assertions can fail: a header with a wrong offset is rejected.
    let wrong = dir.join("wrong.c");
    std::fs::write(
        &wrong,
        "#include \"vservo.h\"\nVSERVO_ASSERT_OFFSET(vservo_PoseCommand, k, 80);\n",
    )
    .expect("source");
    let rejected = Command::new("cc")
        .args(["-std=c11", "-fsyntax-only", "-I"])
        .arg(workspace().join("ipc_types/include"))
        .arg(&wrong)
        .output()
        .expect("cc");
    assert!(
        !rejected.status.success(),
        "a false static assertion compiled"
    );
    std::fs::remove_dir_all(&dir).ok();
}
