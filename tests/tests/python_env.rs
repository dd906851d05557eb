//! The cross-language tests' Python environment has the packages they import.

use std::process::Command;

#[test]
fn the_venv_imports_iceoryx2_and_ur_rtde() {
    let python = vservo_tests::python::interpreter();
    let out = Command::new(&python)
        .args([
            "-c",
            "import importlib.metadata as m, iceoryx2, rtde_receive; \
             print(m.version('iceoryx2'), m.version('ur_rtde'))",
        ])
        .output()
        .expect("running the venv's python");
    assert!(
        out.status.success(),
        "{}: {}",
        python.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let versions = String::from_utf8_lossy(&out.stdout);
    assert!(
        versions.starts_with("0.10."),
        "iceoryx2 version: {versions}"
    );
}
