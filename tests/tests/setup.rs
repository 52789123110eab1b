//! `deploy/pipeline up` on a fresh machine: it installs the Debian packages that are missing
//! (through `deploy/setup`, the one implementation `deploy/test` uses too), builds, and only then
//! runs the pipeline. A real fresh machine cannot be had inside the suite, so the package
//! manager, `cargo` and `id` are stand-ins on `PATH` that log what they are asked; everything
//! else (bash, the scripts) is real.

mod util;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const PACKAGES: &str = "libmujoco-dev gcc pkg-config fonts-dejavu-core";

/// A `PATH` holding only the real tools the scripts use and the stand-ins, and the log the
/// stand-ins append to.
struct FakeMachine {
    dir: tempfile::TempDir,
}

impl FakeMachine {
    /// `installed`: packages `dpkg-query` reports installed; `uid`: what `id -u` says; `sudo`:
    /// whether a `sudo` exists.
    fn new(installed: &[&str], uid: u32, sudo: bool) -> FakeMachine {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("path");
        std::fs::create_dir(&path).unwrap();
        for tool in [
            "bash", "env", "grep", "sed", "dirname", "cat", "mkdir", "chmod",
        ] {
            let real = which(tool);
            std::os::unix::fs::symlink(real, path.join(tool)).unwrap();
        }
        let log = dir.path().join("log");
        let bin = dir.path().join("bin");
        let script = |name: &str, body: String| {
            let p = path.join(name);
            std::fs::write(&p, format!("#!{}\n{body}", which("bash").display())).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
        };
        let installed = installed.join(" ");
        script(
            "dpkg-query",
            format!(
                "for p in {installed}; do [ \"${{@: -1}}\" = \"$p\" ] && {{ printf 'install ok installed'; exit 0; }}; done\n\
                 echo \"dpkg-query: no packages found matching ${{@: -1}}\" >&2; exit 1\n"
            ),
        );
        script(
            "apt-get",
            format!(
                "echo \"apt-get $* (DEBIAN_FRONTEND=$DEBIAN_FRONTEND)\" >>{}\n",
                log.display()
            ),
        );
        if sudo {
            script(
                "sudo",
                format!("echo \"sudo $1\" >>{}\nexec \"$@\"\n", log.display()),
            );
        }
        script("id", format!("echo {uid}\n"));
        // The build makes the binaries deploy/pipeline needs; its `pipeline` says how it was run.
        script(
            "cargo",
            format!(
                "echo \"cargo $*\" >>{log}\nmkdir -p {bin}\n\
                 for b in reservoir epuck-sim; do printf '#!/bin/sh\\n' >{bin}/$b; chmod +x {bin}/$b; done\n\
                 printf '#!/bin/sh\\necho \"pipeline $*\" >>{log}\\n' >{bin}/pipeline; chmod +x {bin}/pipeline\n",
                log = log.display(),
                bin = bin.display()
            ),
        );
        FakeMachine { dir }
    }

    fn path(&self) -> PathBuf {
        self.dir.path().join("path")
    }

    fn bin(&self) -> PathBuf {
        self.dir.path().join("bin")
    }

    fn log(&self) -> Vec<String> {
        std::fs::read_to_string(self.dir.path().join("log"))
            .unwrap_or_default()
            .lines()
            .map(str::to_string)
            .collect()
    }

    fn run(&self, script: &str, args: &[&str]) -> (std::process::ExitStatus, String, String) {
        let mut cmd = Command::new(which("bash"));
        cmd.arg(util::root().join(script))
            .args(args)
            .env_clear()
            .env("PATH", self.path())
            .env("HOME", self.dir.path())
            .env("ECHOLOC_BIN_DIR", self.bin());
        util::run(cmd, Duration::from_secs(60))
    }
}

fn which(tool: &str) -> PathBuf {
    for dir in ["/usr/bin", "/bin", "/usr/local/bin"] {
        let p = Path::new(dir).join(tool);
        if p.is_file() {
            return p;
        }
    }
    panic!("{tool} not found in /usr/bin, /bin or /usr/local/bin");
}

#[test]
fn up_on_a_machine_without_the_packages_installs_them_builds_then_runs() {
    let m = FakeMachine::new(&["gcc"], 0, false);
    let (status, out, err) = m.run("deploy/pipeline", &["up"]);
    assert!(status.success(), "{status}: {err}");
    let log = m.log();
    let root = util::root();
    assert_eq!(
        log,
        vec![
            "apt-get update -qq (DEBIAN_FRONTEND=)".to_string(),
            "apt-get install -y -qq --no-install-recommends libmujoco-dev pkg-config fonts-dejavu-core (DEBIAN_FRONTEND=noninteractive)".to_string(),
            "cargo build --release --workspace --bins".to_string(),
            format!("pipeline --root {} --bin-dir {} up", root.display(), m.bin().display()),
        ],
        "{err}"
    );
    assert!(err.contains("binaries missing"), "{err}");
    assert!(
        out.contains("installing Debian packages: libmujoco-dev pkg-config fonts-dejavu-core"),
        "{out}"
    );

    // Now the machine is set up: a second `up` neither installs nor builds.
    let (status, _out, err) = m.run("deploy/pipeline", &["up"]);
    assert!(status.success(), "{status}: {err}");
    assert_eq!(m.log().len(), 5, "{:?}", m.log());
    assert!(m.log()[4].starts_with("pipeline "));
}

#[test]
fn setup_installs_nothing_when_every_package_is_there_and_uses_sudo_when_not_root() {
    let all: Vec<&str> = PACKAGES.split(' ').collect();
    let m = FakeMachine::new(&all, 0, false);
    let (status, out, err) = m.run("deploy/setup", &["--no-build"]);
    assert!(status.success(), "{status}: {err}");
    assert!(m.log().is_empty(), "{:?}", m.log());
    assert!(out.contains("Debian packages present"), "{out}");

    let m = FakeMachine::new(&[], 1000, true);
    let (status, _out, err) = m.run("deploy/setup", &["--no-build"]);
    assert!(status.success(), "{status}: {err}");
    let log = m.log();
    assert_eq!(log[0], "sudo apt-get");
    assert_eq!(log[2], "sudo env");
    assert_eq!(
        log[3],
        format!("apt-get install -y -qq --no-install-recommends {PACKAGES} (DEBIAN_FRONTEND=noninteractive)")
    );
}

#[test]
fn setup_without_root_or_sudo_names_the_packages_and_the_command() {
    let m = FakeMachine::new(&["gcc", "pkg-config"], 1000, false);
    let (status, _out, err) = m.run("deploy/pipeline", &["up"]);
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains("not root and no sudo")
            && err.contains("apt-get install libmujoco-dev fonts-dejavu-core"),
        "{err}"
    );
    assert!(
        m.log().is_empty(),
        "nothing installed or built: {:?}",
        m.log()
    );

    let (status, _out, err) = m.run("deploy/setup", &["--bogus"]);
    assert_eq!(status.code(), Some(2));
    assert!(err.contains("unknown option --bogus"), "{err}");
}
