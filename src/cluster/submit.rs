//! `medial-stream submit`: the sbatch script of a job, and its submission to Slurm.
//!
//! The script runs this same binary under `srun --mpi=pmix` (or `mpirun`) with the same job
//! file and overrides. It asks for `--requeue`: a preempted or failed job that Slurm starts
//! again simply reruns the job, which resumes from the run directory's manifest (finished
//! stages are reused, the kernel resumes per block). `--force` is never put in the script,
//! since a requeued job must continue, not start over.

use std::path::{Path, PathBuf};

use crate::error::{Error, IoContext, Result};

/// How the script starts the ranks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Launcher {
    /// `srun --mpi=pmix` (Slurm's own launcher; the default).
    #[default]
    Srun,
    /// `mpirun` inside the allocation (Open MPI reads the allocation from Slurm).
    Mpirun,
}

impl std::str::FromStr for Launcher {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "srun" => Ok(Launcher::Srun),
            "mpirun" => Ok(Launcher::Mpirun),
            _ => Err(format!("expected `srun` or `mpirun`, got `{s}`")),
        }
    }
}

/// The resources and launcher of a submission.
#[derive(Debug, Clone, Default)]
pub struct SubmitOptions {
    /// `#SBATCH --nodes`.
    pub nodes: Option<u32>,
    /// `#SBATCH --ntasks`: the number of MPI ranks.
    pub ntasks: Option<u32>,
    /// `#SBATCH --time`, e.g. `01:30:00` or `2-00:00:00`.
    pub time: Option<String>,
    /// `#SBATCH --partition`.
    pub partition: Option<String>,
    /// How the ranks are started.
    pub launcher: Launcher,
}

/// What the script needs to know about the job.
#[derive(Debug, Clone)]
pub struct JobCommand {
    /// The medial-stream binary (absolute).
    pub exe: PathBuf,
    /// The working directory the job runs in (relative paths of the job resolve there).
    pub workdir: PathBuf,
    /// Arguments after the binary, e.g. `run --config /abs/job.toml --set eigen.count=50`.
    pub args: Vec<String>,
    /// The run directory (absolute): Slurm's log goes there.
    pub run_dir: PathBuf,
}

/// `s` quoted for a POSIX shell.
pub fn shell_quote(s: &str) -> String {
    let plain = !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_./=:,+@%".contains(&b));
    if plain {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

fn check_word(key: &str, value: &str, allowed: &[u8]) -> Result<()> {
    let ok = !value.is_empty()
        && value
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || allowed.contains(&b));
    if ok {
        Ok(())
    } else {
        Err(Error::config(
            key,
            format!("`{value}` is not a valid Slurm value here"),
        ))
    }
}

/// The sbatch script.
///
/// # Errors
/// [`Error::Config`] for a `time` or `partition` Slurm would not accept (or that would break
/// the script's header), or zero nodes or tasks.
pub fn sbatch_script(job: &JobCommand, opts: &SubmitOptions) -> Result<String> {
    let mut head = vec![
        "#SBATCH --job-name=medial-stream".to_string(),
        "#SBATCH --requeue".to_string(),
        "#SBATCH --open-mode=append".to_string(),
        format!(
            "#SBATCH --output={}",
            shell_quote(&job.run_dir.join("slurm-%j.out").to_string_lossy())
        ),
        format!(
            "#SBATCH --chdir={}",
            shell_quote(&job.workdir.to_string_lossy())
        ),
    ];
    if let Some(n) = opts.nodes {
        if n == 0 {
            return Err(Error::config("--nodes", "must be at least 1"));
        }
        head.push(format!("#SBATCH --nodes={n}"));
    }
    if let Some(n) = opts.ntasks {
        if n == 0 {
            return Err(Error::config("--ntasks", "must be at least 1"));
        }
        head.push(format!("#SBATCH --ntasks={n}"));
    }
    if let Some(t) = &opts.time {
        check_word("--time", t, b":-")?;
        head.push(format!("#SBATCH --time={t}"));
    }
    if let Some(p) = &opts.partition {
        check_word("--partition", p, b"_.-,")?;
        head.push(format!("#SBATCH --partition={p}"));
    }
    let launch = match opts.launcher {
        Launcher::Srun => "srun --mpi=pmix".to_string(),
        Launcher::Mpirun => "mpirun -n \"$SLURM_NTASKS\"".to_string(),
    };
    let mut cmd = vec![shell_quote(&job.exe.to_string_lossy())];
    cmd.extend(job.args.iter().map(|a| shell_quote(a)));
    Ok(format!(
        "#!/bin/bash\n\
         # Written by `medial-stream submit`. Submit with `sbatch THIS_FILE`. A requeued or\n\
         # resubmitted job continues from the run directory's manifest.\n\
         {}\n\
         set -euo pipefail\n\
         echo \"medial-stream: job $SLURM_JOB_ID (restart ${{SLURM_RESTART_COUNT:-0}}) on $(hostname)\"\n\
         exec {launch} {}\n",
        head.join("\n"),
        cmd.join(" ")
    ))
}

/// Submit `script` with `sbatch --parsable`; returns the job id.
///
/// # Errors
/// [`Error::Io`] when `sbatch` cannot be started; [`Error::RunDir`] when it refuses the job
/// (its message included).
pub fn sbatch(script: &Path) -> Result<String> {
    let out = std::process::Command::new("sbatch")
        .arg("--parsable")
        .arg(script)
        .output()
        .at(Path::new("sbatch"))?;
    if !out.status.success() {
        return Err(Error::RunDir {
            path: script.to_path_buf(),
            reason: format!(
                "sbatch refused the job ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        });
    }
    let text = String::from_utf8_lossy(&out.stdout);
    // `--parsable` prints `jobid` or `jobid;cluster`.
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        return Err(Error::RunDir {
            path: script.to_path_buf(),
            reason: format!("sbatch printed no job id: `{}`", text.trim()),
        });
    }
    Ok(id)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job() -> JobCommand {
        JobCommand {
            exe: "/opt/bin/medial-stream".into(),
            workdir: "/home/u/work dir".into(),
            args: vec![
                "run".into(),
                "--config".into(),
                "/home/u/job.toml".into(),
                "--set".into(),
                "job.input=\"it's.ply\"".into(),
            ],
            run_dir: "/scratch/run".into(),
        }
    }

    #[test]
    fn script_requeues_and_runs_the_same_job_under_srun() {
        let opts = SubmitOptions {
            nodes: Some(2),
            ntasks: Some(8),
            time: Some("01:30:00".into()),
            partition: Some("batch".into()),
            launcher: Launcher::Srun,
        };
        let s = sbatch_script(&job(), &opts).unwrap();
        assert!(s.starts_with("#!/bin/bash\n"));
        for line in [
            "#SBATCH --requeue",
            "#SBATCH --nodes=2",
            "#SBATCH --ntasks=8",
            "#SBATCH --time=01:30:00",
            "#SBATCH --partition=batch",
            "#SBATCH --output=/scratch/run/slurm-%j.out",
            "#SBATCH --chdir='/home/u/work dir'",
        ] {
            assert!(s.lines().any(|l| l == line), "missing `{line}` in\n{s}");
        }
        let exec = s.lines().find(|l| l.starts_with("exec ")).unwrap();
        assert_eq!(
            exec,
            r#"exec srun --mpi=pmix /opt/bin/medial-stream run --config /home/u/job.toml --set 'job.input="it'\''s.ply"'"#
        );
        assert!(!s.contains("--force"));
        // Every header line comes before the first command (sbatch stops reading there).
        let first_cmd = s.lines().position(|l| l.starts_with("set ")).unwrap();
        assert!(s
            .lines()
            .enumerate()
            .all(|(i, l)| !l.starts_with("#SBATCH") || i < first_cmd));
    }

    #[test]
    fn mpirun_launcher_and_bad_values() {
        let opts = SubmitOptions {
            launcher: Launcher::Mpirun,
            ..Default::default()
        };
        let s = sbatch_script(&job(), &opts).unwrap();
        assert!(s.contains("exec mpirun -n \"$SLURM_NTASKS\" /opt/bin/medial-stream run"));
        assert!(!s.contains("--ntasks"));
        for (time, part) in [(Some("1:00\n#SBATCH --x"), None), (None, Some("a b"))] {
            let bad = SubmitOptions {
                time: time.map(String::from),
                partition: part.map(String::from),
                ..Default::default()
            };
            assert!(matches!(
                sbatch_script(&job(), &bad),
                Err(Error::Config { .. })
            ));
        }
        let zero = SubmitOptions {
            ntasks: Some(0),
            ..Default::default()
        };
        assert!(sbatch_script(&job(), &zero).is_err());
    }

    #[test]
    fn quoting_round_trips_through_a_shell() {
        let nasty = [
            "plain",
            "with space",
            "it's",
            "$HOME",
            "a\"b",
            "",
            "x=\"y\"",
        ];
        let line: Vec<String> = nasty.iter().map(|s| shell_quote(s)).collect();
        let out = std::process::Command::new("sh")
            .arg("-c")
            .arg(format!("printf '%s\\n' {}", line.join(" ")))
            .output()
            .unwrap();
        let got: Vec<&str> = std::str::from_utf8(&out.stdout).unwrap().lines().collect();
        assert_eq!(got, nasty);
    }
}
