//! The `medial-stream` command line: parse arguments, call the library, map errors to one
//! line on stderr and an exit code (1: the run failed; 2: bad usage or configuration).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use medial_stream::cluster::{self, submit};
use medial_stream::config::JobConfig;
use medial_stream::eval::DEFAULT_FSCORE_THRESHOLD;
use medial_stream::pipeline::progress::{self, Display, Progress};
use medial_stream::pipeline::{self, inspect, RunOptions};
use medial_stream::Error;

/// Volume-aware distances, volumetric segmentation and reconstruction by parts of 3D scans
/// with the medial kernel (Berger & Silva 2012).
///
/// `medial-stream --config job.toml` runs a whole job into its run directory; a rerun reuses
/// every stage that is complete and valid. Try `medial-stream --config config/demo.toml`.
#[derive(Parser, Debug)]
#[command(
    name = "medial-stream",
    version,
    about,
    long_about,
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(flatten)]
    job: JobArgs,
    #[command(subcommand)]
    command: Option<Command>,
}

/// How to name a job: a job file and/or `--set` overrides.
#[derive(Args, Debug, Clone)]
struct JobArgs {
    /// The job file (TOML). Optional when `--set job.input=...` names the input.
    #[arg(short, long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Override a job key: `--set section.key=value`, the value read as TOML
    /// (`--set eigen.count=50`, `--set 'job.input="scan.ply"'`); a bare word is a string.
    /// Repeatable; later ones win.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Start over in a run directory that was made from another input.
    #[arg(long)]
    force: bool,
    /// Print nothing but errors.
    #[arg(short, long)]
    quiet: bool,
    /// Also write the stages' progress to FILE as JSON lines (start, progress and finish
    /// events with counts and elapsed seconds).
    #[arg(long, value_name = "FILE")]
    progress: Option<PathBuf>,
}

/// A job and how to print what is said about it.
#[derive(Args, Debug, Clone)]
struct ReportArgs {
    #[command(flatten)]
    job: JobArgs,
    /// Print one JSON object instead of text, for scripts.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a job (the default when no subcommand is given).
    Run(JobArgs),
    /// Print a cloud's header, point count, bounding box and whether it has normals.
    Info {
        /// A .ply, .xyz/.pts/.txt, .las/.laz or .e57 file, or a built-in demo shape such as
        /// `builtin:hand-missing` (at the default `ingest.builtin_points`).
        file: PathBuf,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Check a job file (and `--set` overrides) and print it fully resolved, defaults included
    /// (as TOML, or JSON with `--json`).
    Check(ReportArgs),
    /// Print the stage graph with each stage's state in the run directory (done, stale,
    /// corrupt, partial, not started) and what a run would do. Writes nothing.
    Plan(ReportArgs),
    /// Write a Slurm batch script (`--requeue`) that runs the job on MPI ranks with
    /// `srun --mpi=pmix` (or `mpirun`); with `--now` submit it and print the job id.
    /// Running the script needs a build with `--features mpi`.
    Submit(SubmitArgs),
    /// Export a finished run's results for other tools.
    #[command(subcommand)]
    Export(ExportWhat),
    /// Write the diffusion distance from one point to every point of a finished run's cloud
    /// as a PLY with a `scalar_distance` property.
    Distance {
        /// The run directory.
        #[arg(long, value_name = "DIR")]
        run: PathBuf,
        /// The source point: an index into the input cloud.
        #[arg(
            long,
            value_name = "INDEX",
            conflicts_with = "near",
            required_unless_present = "near"
        )]
        source: Option<usize>,
        /// The source point: the input point nearest to x,y,z (input coordinates).
        #[arg(long, value_name = "X,Y,Z", value_parser = parse_xyz)]
        near: Option<[f64; 3]>,
        /// Output PLY (default: RUN/distance-INDEX.ply).
        #[arg(short, long, value_name = "FILE")]
        output: Option<PathBuf>,
    },
    /// Compare a mesh with a reference mesh: size and topology of both, sampled symmetric
    /// Chamfer and Hausdorff distances (absolute and in % of the reference's bounding-box
    /// diagonal), F-score, normal consistency, area ratio, and the mesh's self-intersections
    /// (definitions: the library's `eval` module).
    Compare {
        /// The mesh to measure (PLY with a `face` element).
        mesh: PathBuf,
        /// The reference surface (PLY with a `face` element), e.g. a ground-truth mesh.
        reference: PathBuf,
        /// Area-uniform samples drawn on each surface.
        #[arg(long, value_name = "N", default_value_t = 100_000)]
        samples: usize,
        /// Seed of the sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The F-score's distance threshold as a fraction of the reference's bounding-box
        /// diagonal.
        #[arg(long, value_name = "FRACTION", default_value_t = DEFAULT_FSCORE_THRESHOLD)]
        fscore_threshold: f64,
        /// Count the mesh's self-intersecting face pairs: `auto` does for meshes of fewer than
        /// 2,000,000 faces.
        #[arg(long, value_name = "WHEN", value_enum, default_value_t = Check::Auto)]
        self_intersections: Check,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// When `compare` runs an optional check.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Check {
    /// When the mesh is small enough for it to take seconds.
    Auto,
    /// Always.
    Always,
    /// Never.
    Never,
}

/// `--self-intersections auto` checks meshes below this many faces. Measured on 2 cores: the
/// check adds about 1 s to `compare` at 500k faces and 5 s at 1.8M (with 0.5 GB resident for
/// the whole comparison); well beyond, it is more than a quick report should spend unasked.
const SELF_INTERSECTION_AUTO_FACES: usize = 2_000_000;

/// `medial-stream submit`: the job and the Slurm resources.
#[derive(Args, Debug)]
struct SubmitArgs {
    #[command(flatten)]
    job: JobArgs,
    /// Submit the script with `sbatch` and print the job id.
    #[arg(long)]
    now: bool,
    /// Nodes (`#SBATCH --nodes`).
    #[arg(long, value_name = "N")]
    nodes: Option<u32>,
    /// MPI ranks (`#SBATCH --ntasks`).
    #[arg(long, value_name = "N")]
    ntasks: Option<u32>,
    /// Wall-time limit (`#SBATCH --time`).
    #[arg(long, value_name = "HH:MM:SS")]
    time: Option<String>,
    /// Partition (`#SBATCH --partition`).
    #[arg(long, value_name = "P")]
    partition: Option<String>,
    /// How the script starts the ranks: `srun` (`srun --mpi=pmix`) or `mpirun`.
    #[arg(long, value_name = "srun|mpirun", default_value = "srun")]
    launcher: submit::Launcher,
    /// Where to write the script (default: RUN_DIR/submit.sbatch).
    #[arg(short, long, value_name = "FILE")]
    output: Option<PathBuf>,
}

#[derive(Subcommand, Debug)]
enum ExportWhat {
    /// The kernel as a MatrixMarket coordinate file (general, real, 1-based; scipy.io.mmread
    /// and MATLAB read it) or, for `-o FILE.npz`, as SciPy's CSR archive
    /// (scipy.sparse.load_npz), optionally the initial DUB balls as CSV.
    Kernel {
        /// The run directory.
        #[arg(long, value_name = "DIR")]
        run: PathBuf,
        /// Output file: `.mtx` (MatrixMarket) or `.npz` (SciPy CSR).
        #[arg(short, long, value_name = "FILE.mtx|FILE.npz")]
        output: PathBuf,
        /// Also write the per-point DUB balls (index, centre, radius) as CSV here.
        #[arg(long, value_name = "FILE.csv")]
        dub: Option<PathBuf>,
    },
}

fn parse_xyz(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|c| {
            c.trim()
                .parse::<f64>()
                .map_err(|_| format!("`{c}` is not a number"))
        })
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("expected x,y,z (three finite numbers), got `{s}`")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Under mpirun/srun: MPI until the end of main (dropping the session finalises it).
    #[cfg(feature = "mpi")]
    let _mpi = cluster::mpi::init();
    let world = cluster::world();
    let quiet = match &cli.command {
        Some(Command::Run(j)) => j.quiet,
        Some(Command::Check(r)) | Some(Command::Plan(r)) => r.job.quiet,
        Some(Command::Submit(s)) => s.job.quiet,
        _ => cli.job.quiet,
    };
    // Rank 0 speaks for the job; the other ranks report only warnings and errors.
    init_logging(quiet || world.rank() != 0);
    let result = match cli.command {
        None => run(&cli.job),
        Some(Command::Run(j)) => run(&j),
        Some(Command::Check(r)) => check(&r),
        Some(Command::Plan(r)) => plan(&r),
        Some(Command::Submit(s)) => submit_job(&s),
        Some(Command::Info { file, json }) => info(&file, json),
        Some(Command::Export(ExportWhat::Kernel { run, output, dub })) => {
            export_kernel(&run, &output, dub.as_deref())
        }
        Some(Command::Distance {
            run,
            source,
            near,
            output,
        }) => distance(&run, source, near, output),
        Some(Command::Compare {
            mesh,
            reference,
            samples,
            seed,
            fscore_threshold,
            self_intersections,
            json,
        }) => compare_meshes(
            &mesh,
            &reference,
            &CompareOptions {
                samples,
                seed,
                fscore_threshold,
                self_intersections,
                json,
            },
        ),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Our errors carry their context in one line already; `{:#}` would repeat the
            // source error after it.
            match e.downcast_ref::<Error>() {
                Some(Error::Budget {
                    stage,
                    requested,
                    available,
                }) => eprintln!(
                    "medial-stream: error: {stage}: needs at least {} but the memory budget \
                     leaves it {} (raise job.memory_budget)",
                    mib(*requested),
                    mib(*available)
                ),
                _ => eprintln!("medial-stream: error: {e}"),
            }
            let usage = e
                .downcast_ref::<Error>()
                .is_some_and(|e| matches!(e, Error::Config { .. }));
            let code = if usage { 2 } else { 1 };
            if world.size() > 1 {
                // Other ranks may wait in a collective for this one: end them all.
                eprintln!("medial-stream: {}: aborting the job", world.describe());
                world.abort(code.into());
            }
            ExitCode::from(code)
        }
    }
}

/// Bytes as MiB with one decimal.
fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

/// The log filter: `RUST_LOG`, the convention (`RUST_LOG=debug`,
/// `RUST_LOG=medial_stream=trace`), or `MEDIAL_LOG`, the older name, which wins when both are
/// set (it can only have been meant for this program); else `info` (`warn` with `--quiet`).
fn init_logging(quiet: bool) {
    let default = if quiet { "warn" } else { "info" };
    let filter = tracing_subscriber::EnvFilter::try_from_env("MEDIAL_LOG")
        .or_else(|_| tracing_subscriber::EnvFilter::try_from_env("RUST_LOG"))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(progress::stderr)
        .with_target(false)
        .init();
}

fn load(j: &JobArgs) -> anyhow::Result<(JobConfig, medial_stream::config::Source)> {
    Ok(JobConfig::load(j.config.as_deref(), &j.sets)?)
}

fn run(j: &JobArgs) -> anyhow::Result<()> {
    if j.config.is_none() && j.sets.is_empty() {
        anyhow::bail!(Error::config(
            "job.input",
            "no job given: use --config job.toml or --set job.input=FILE (see --help)"
        ));
    }
    let (cfg, source) = load(j)?;
    let opts = RunOptions {
        force: j.force,
        quiet: j.quiet,
    };
    // Rank 0 speaks for the job (under MPI the other ranks draw nothing).
    let display = if j.quiet || cluster::world().rank() != 0 {
        Display::Silent
    } else if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        Display::Bars
    } else {
        Display::Log
    };
    let progress = Progress::new(display, j.progress.as_deref())?;
    let summary = pipeline::job::run_reporting(&cfg, &source, &opts, &progress)?;
    if !j.quiet && cluster::world().rank() == 0 {
        println!("{}", summary.render());
    }
    Ok(())
}

fn submit_job(a: &SubmitArgs) -> anyhow::Result<()> {
    let j = &a.job;
    if j.config.is_none() && j.sets.is_empty() {
        anyhow::bail!(Error::config(
            "job.input",
            "no job given: use --config job.toml or --set job.input=FILE (see --help)"
        ));
    }
    let (cfg, source) = load(j)?;
    // Open the run directory now: one made from another input is refused here, not hours
    // later in the queue; `--force` starts over now and is not repeated by a requeued job.
    let input_fp = pipeline::graph::input_fingerprint(&cfg, &source)?;
    let opts = RunOptions {
        force: j.force,
        quiet: j.quiet,
    };
    pipeline::Runner::open(&cfg.job.run_dir, &cfg.job.input, &input_fp, &opts)?;
    let cwd = std::env::current_dir()?;
    let mut args = vec!["run".to_string()];
    if let Some(c) = &j.config {
        args.push("--config".into());
        args.push(cwd.join(c).to_string_lossy().into_owned());
    }
    for s in &j.sets {
        args.push("--set".into());
        args.push(s.clone());
    }
    if j.quiet {
        args.push("--quiet".into());
    }
    let run_dir = cwd.join(&cfg.job.run_dir);
    let job = submit::JobCommand {
        exe: std::env::current_exe()?,
        workdir: cwd,
        args,
        run_dir: run_dir.clone(),
    };
    let opts = submit::SubmitOptions {
        nodes: a.nodes,
        ntasks: a.ntasks,
        time: a.time.clone(),
        partition: a.partition.clone(),
        launcher: a.launcher,
    };
    let script = submit::sbatch_script(&job, &opts)?;
    let path = a
        .output
        .clone()
        .unwrap_or_else(|| run_dir.join("submit.sbatch"));
    medial_stream::io::atomic::write_bytes_atomic(&path, script.as_bytes())?;
    if a.now {
        eprintln!("wrote {}", path.display());
        let id = submit::sbatch(&path)?;
        println!("{id}");
    } else {
        println!(
            "wrote {} (submit it with `sbatch {}`)",
            path.display(),
            path.display()
        );
    }
    Ok(())
}

fn export_kernel(
    run: &std::path::Path,
    out: &std::path::Path,
    dub: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let nnz = inspect::export_kernel(run, out, dub)?;
    println!("wrote {} ({nnz} entries)", out.display());
    if let Some(d) = dub {
        println!("wrote {}", d.display());
    }
    Ok(())
}

fn distance(
    run: &std::path::Path,
    source: Option<usize>,
    near: Option<[f64; 3]>,
    output: Option<PathBuf>,
) -> anyhow::Result<()> {
    let src = match (source, near) {
        (Some(i), _) => inspect::SourcePoint::Index(i),
        (None, Some(q)) => inspect::SourcePoint::Near(q),
        (None, None) => unreachable!("clap requires --source or --near"),
    };
    let (s, out) = inspect::distance_field(run, src, output.as_deref())?;
    println!("wrote {} (source point {s})", out.display());
    Ok(())
}

fn check(r: &ReportArgs) -> anyhow::Result<()> {
    let (cfg, _) = load(&r.job)?;
    if r.json {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
    } else {
        print!("{}", toml::to_string(&cfg)?);
    }
    Ok(())
}

fn plan(r: &ReportArgs) -> anyhow::Result<()> {
    let (cfg, source) = load(&r.job)?;
    let plan = pipeline::graph::plan(&cfg, &source)?;
    if r.json {
        println!("{}", serde_json::to_string_pretty(&plan.to_json())?);
    } else {
        print!("{}", plan.render());
    }
    Ok(())
}

fn info(file: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let defaults = medial_stream::config::JobConfig::default();
    let info =
        medial_stream::io::inspect_input(file, defaults.ingest.builtin_points, defaults.job.seed)?;
    if json {
        let bbox = info
            .bbox
            .map(|b| serde_json::json!({"min": b.min, "max": b.max, "diagonal": b.diagonal()}));
        let out = serde_json::json!({
            "file": file,
            "format": info.format,
            "points": info.count,
            "normals": info.has_normals,
            "bbox": bbox,
            "properties": info.properties,
            "header": info.header,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!("file:     {}", file.display());
    println!("format:   {}", info.format);
    println!("points:   {}", info.count);
    println!("normals:  {}", if info.has_normals { "yes" } else { "no" });
    if let Some(b) = info.bbox {
        // Six decimals for the sizes of real scans; scientific beyond, where fixed notation
        // would print hundreds of digits.
        let c = |v: f64| {
            if v.abs() < 1e9 {
                format!("{v:.6}")
            } else {
                format!("{v:.6e}")
            }
        };
        println!(
            "bbox:     [{}, {}, {}] .. [{}, {}, {}]  (diagonal {})",
            c(b.min[0]),
            c(b.min[1]),
            c(b.min[2]),
            c(b.max[0]),
            c(b.max[1]),
            c(b.max[2]),
            c(b.diagonal())
        );
    }
    if !info.properties.is_empty() {
        println!("properties: {}", info.properties.join(" "));
    }
    if let Some(h) = info.header {
        println!("header:\n{}", h.trim_end());
    }
    Ok(())
}

/// `medial-stream compare`'s options.
struct CompareOptions {
    samples: usize,
    seed: u64,
    fscore_threshold: f64,
    self_intersections: Check,
    json: bool,
}

fn compare_meshes(
    mesh: &std::path::Path,
    reference: &std::path::Path,
    o: &CompareOptions,
) -> anyhow::Result<()> {
    use medial_stream::eval::{self, MeshSummary};
    if o.samples == 0 {
        anyhow::bail!(Error::config("--samples", "must be at least 1"));
    }
    if !(o.fscore_threshold > 0.0 && o.fscore_threshold.is_finite()) {
        anyhow::bail!(Error::config(
            "--fscore-threshold",
            "must be a positive fraction of the reference's diagonal"
        ));
    }
    let read =
        |path: &std::path::Path| -> anyhow::Result<(medial_stream::data::mesh::Mesh, MeshSummary)> {
            let m = medial_stream::io::ply::read_mesh(path)?;
            let s = eval::summarize(&m);
            if s.area <= 0.0 || !s.area.is_finite() {
                anyhow::bail!(Error::input(
                    path,
                    "faces",
                    "no face of positive area: nothing to compare"
                ));
            }
            Ok((m, s))
        };
    let (a, sa) = read(mesh)?;
    let (b, sb) = read(reference)?;
    let check_self = match o.self_intersections {
        Check::Always => true,
        Check::Never => false,
        Check::Auto => a.faces.len() < SELF_INTERSECTION_AUTO_FACES,
    };
    let params = eval::QualityParams {
        samples: o.samples,
        seed: o.seed,
        fscore_threshold: o.fscore_threshold,
        self_intersections: check_self,
    };
    let q = eval::evaluate(&a, &b, &params);
    let d = &q.distance;
    let diag = sb.diagonal();
    let pct = |v: f64| 100.0 * v / diag;
    if o.json {
        // The headline figures at the top level so that scripts read them directly; the
        // details in `distance` and `normals`.
        let si = q.self_intersections;
        let out = serde_json::json!({
            "mesh": { "path": mesh, "summary": sa },
            "reference": { "path": reference, "summary": sb },
            "seed": o.seed,
            "reference_diagonal": diag,
            "distance": d,
            "chamfer_percent": pct(d.chamfer),
            "hausdorff_percent": pct(d.hausdorff),
            "fscore": q.fscore.fscore,
            "precision": q.fscore.precision,
            "recall": q.fscore.recall,
            "fscore_threshold": q.fscore.threshold,
            "fscore_threshold_fraction": q.fscore.threshold_fraction,
            "normal_consistency": q.normals.consistency,
            "normal_consistency_signed": q.normals.signed,
            "normals": q.normals,
            "area_ratio": q.area_ratio,
            "self_intersections": si.map(|s| s.pairs),
            "self_intersecting_faces": si.map(|s| s.faces),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let genus = |s: &MeshSummary| -> String {
        let g = |x: &Option<u32>| x.map_or("open".to_string(), |g| g.to_string());
        if s.genus.len() <= 10 {
            return s.genus.iter().map(g).collect::<Vec<_>>().join(" ");
        }
        // Many components: how many of each genus.
        let mut counts = std::collections::BTreeMap::new();
        for x in &s.genus {
            *counts.entry(*x).or_insert(0usize) += 1;
        }
        counts
            .iter()
            .map(|(x, n)| format!("{}\u{d7}{n}", g(x)))
            .collect::<Vec<_>>()
            .join(" ")
    };
    for (what, path, s) in [("mesh", mesh, &sa), ("reference", reference, &sb)] {
        println!("{what}: {}", path.display());
        println!(
            "  vertices {}, faces {}, components {}, genus per component: {}",
            s.vertices,
            s.faces,
            s.components,
            genus(s)
        );
        println!(
            "  closed manifold: {} (boundary edges {}, non-manifold edges {}, inconsistently \
             oriented edges {}); area {:.6}; bbox diagonal {:.6}",
            if s.closed_manifold { "yes" } else { "no" },
            s.boundary_edges,
            s.non_manifold_edges,
            s.inconsistent_edges,
            s.area,
            s.diagonal()
        );
    }
    println!("samples:   {} per surface (seed {})", o.samples, o.seed);
    println!(
        "chamfer:   {:.6e} ({:.4} % of the reference diagonal; mean mesh->reference {:.6e}, \
         reference->mesh {:.6e})",
        d.chamfer,
        pct(d.chamfer),
        d.mean_a_to_b,
        d.mean_b_to_a
    );
    println!(
        "hausdorff: {:.6e} ({:.4} % of the reference diagonal; max mesh->reference {:.6e}, \
         reference->mesh {:.6e})",
        d.hausdorff,
        pct(d.hausdorff),
        d.max_a_to_b,
        d.max_b_to_a
    );
    let f = &q.fscore;
    println!(
        "fscore:    {:.6} (threshold {:.6e}, {} % of the reference diagonal; precision {:.6}, \
         recall {:.6})",
        f.fscore,
        f.threshold,
        100.0 * f.threshold_fraction,
        f.precision,
        f.recall
    );
    let n = &q.normals;
    println!(
        "normals:   {:.6} (mean |cos| mesh->reference {:.6}, reference->mesh {:.6}; signed \
         {:.6})",
        n.consistency, n.abs_a_to_b, n.abs_b_to_a, n.signed
    );
    println!(
        "area:      ratio {:.6} (mesh {:.6}, reference {:.6})",
        q.area_ratio, sa.area, sb.area
    );
    match q.self_intersections {
        Some(s) => println!(
            "self-intersections: {} pairs of faces sharing no vertex ({} faces)",
            s.pairs, s.faces
        ),
        None if o.self_intersections == Check::Never => {
            println!("self-intersections: not checked (--self-intersections never)")
        }
        None => println!(
            "self-intersections: not checked ({} faces; --self-intersections always checks)",
            sa.faces
        ),
    }
    Ok(())
}
