//! The run folder a learner works in: which folder (the given one, the newest of a preset, model and
//! seed on `--resume`, or a new one), its lock, the run id, the resolved `config.toml`, and the check
//! that a resumed run goes on with the config it was trained with. None of it touches the network, and
//! the Zenoh learner and serial mode share all of it.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::wire::check_run_id;

use crate::train::args::TrainArgs;
use crate::train::{lock, net};

/// The run a learner works in: what it was asked, its config, folder and identity.
pub(crate) struct Run {
    pub(crate) args: TrainArgs,
    pub(crate) config: Config,
    pub(crate) dir: PathBuf,
    pub(crate) id: String,
    /// The resolved config as `config.toml` holds it (and every checkpoint).
    pub(crate) resolved: String,
    /// This learner incarnation (0 until [`crate::train::setup::setup`] derives it: [`next_epoch`]).
    pub(crate) epoch: u64,
    /// The run folder's lock, held while the learner runs.
    _lock: lock::RunLock,
}

/// Loads the config of `args` and prepares the run folder: `--listen` and free ports (Zenoh only), the run
/// id, the resolved config written out.
pub(crate) fn open_run(args: &TrainArgs) -> Result<Run> {
    let mut config = Config::load(&args.config)?;
    if !args.serial {
        if !args.listen.is_empty() {
            config.zenoh.learner.listen = args.listen.clone();
        }
        config.zenoh.learner.listen =
            config.zenoh.learner.listen.iter().map(|e| resolve_port(e)).collect::<Result<_>>()?;
        if let Some(file) = &args.zenoh_config {
            config.zenoh.learner.config_file = file.clone();
        }
        net::check_listen_security(&config.zenoh, args.insecure)?;
    }
    let dir = run_folder(&config, args)?;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating run folder {}", dir.display()))?;
    let lock = lock::RunLock::acquire(&dir)?;
    if config.run.id.is_empty() {
        config.run.id = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    }
    check_run_id(&config.run.id).map_err(|e| anyhow::anyhow!("{e} (fix: set run.id in the config)"))?;
    let id = config.run.id.clone();
    tch::set_num_threads(args.threads.max(1) as i32);
    let resolved = config.to_toml();
    tracing::info!("run {id} in {}; resolved config:\n{resolved}", dir.display());
    // A resumed run's config is written once it was compared with its checkpoint's (`open_trainee`).
    if !args.resume {
        write_config(&dir, &resolved)?;
    }
    Ok(Run { args: args.clone(), config, dir, id, resolved, epoch: 0, _lock: lock })
}

/// The run folder's record of the epoch of the newest learner incarnation that started in it.
pub(crate) const EPOCH_FILE: &str = "epoch";

/// The epoch of a new learner incarnation in run folder `dir`, resumed from a checkpoint of epoch
/// `resumed` (0: none), with the clock reading `now`; recorded in [`EPOCH_FILE`] (atomically) before it
/// is returned, so before anything of it is published.
///
/// Actors follow only epochs above the one they run (a lower one is an old learner still running after
/// a partition), so an epoch must exceed every earlier incarnation's, including one that crashed before
/// its first checkpoint and one on a host whose clock was ahead: it is the largest of the clock's
/// nanoseconds (a fresh run folder's epochs stay unique across runs), the checkpoint's epoch + 1 and the
/// recorded epoch + 1. A learner restarted on a host whose clock is behind thus still moves up.
pub(crate) fn next_epoch(dir: &Path, resumed: u64, now: SystemTime) -> Result<u64> {
    let path = dir.join(EPOCH_FILE);
    let recorded = match std::fs::read_to_string(&path) {
        Ok(text) => text.trim().parse::<u64>().with_context(|| {
            format!(
                "{} holds {:?}, not an epoch (fix: write into it the highest epoch the run's learner logs                  name, `learner listening on ..., epoch N`, or delete it if no actor of the run is running)",
                path.display(),
                text.trim()
            )
        })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let clock = now.duration_since(UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64);
    let epoch = clock.max(resumed.saturating_add(1)).max(recorded.saturating_add(1));
    if epoch != clock {
        tracing::warn!(
            "learner epoch {epoch} from the run's earlier epochs (checkpoint {resumed}, recorded {recorded}),              not from this host's clock ({clock}), which is behind the host that ran the run before"
        );
    }
    omt_sim::dataset::write_atomically(&path, format!("{epoch}\n").as_bytes())
        .with_context(|| format!("recording the learner epoch in {}", path.display()))?;
    Ok(epoch)
}

/// Writes the run's `config.toml` atomically (a crash leaves the old one or the new one, never half).
fn write_config(dir: &Path, resolved: &str) -> Result<()> {
    omt_sim::dataset::write_atomically(&dir.join("config.toml"), resolved.as_bytes())
        .with_context(|| format!("writing the resolved config into {}", dir.display()))
}

/// The fields of the resolved config `new` that differ from the run's config `old` (both TOML, as
/// [`Config::to_toml`] writes them), as `field: old -> new`, leaving out `[zenoh]` (endpoints and ports
/// may change from one invocation to the next).
pub(crate) fn config_changes(old: &str, new: &str) -> Result<Vec<String>> {
    fn flatten(t: &toml::Table, prefix: &str, out: &mut std::collections::BTreeMap<String, toml::Value>) {
        for (k, v) in t {
            let name = format!("{prefix}{k}");
            match v {
                toml::Value::Table(sub) => flatten(sub, &format!("{name}."), out),
                v => {
                    out.insert(name, v.clone());
                }
            }
        }
    }
    // Through `Config` first, so that a field added since the checkpoint was written (absent there) is
    // compared at its default, not reported as a change.
    let old = Config::from_toml(old, Path::new("the checkpoint's config"))
        .map_or_else(|_| old.to_owned(), |c| c.to_toml());
    let old: toml::Table = toml::from_str(&old).context("reading the config the run was trained with")?;
    let new: toml::Table = toml::from_str(new).context("reading the resolved config")?;
    let (mut a, mut b) = Default::default();
    flatten(&old, "", &mut a);
    flatten(&new, "", &mut b);
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let show = |v: Option<&toml::Value>| v.map_or("(none)".to_owned(), |v| v.to_string());
    Ok(keys
        .into_iter()
        .filter(|k| !k.starts_with("zenoh."))
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| format!("{k}: {} -> {}", show(a.get(k)), show(b.get(k))))
        .collect())
}

/// Refuses to resume `run` with a config that differs from `trained_with` (the checkpoint's, else the
/// run folder's `config.toml`) unless `--allow-config-change`; then writes the run's `config.toml`.
pub(crate) fn check_resumed_config(run: &Run, trained_with: &str) -> Result<()> {
    let old = if trained_with.is_empty() {
        std::fs::read_to_string(run.dir.join("config.toml")).unwrap_or_default()
    } else {
        trained_with.to_owned()
    };
    if !old.is_empty() {
        let changes = config_changes(&old, &run.resolved)?;
        if !changes.is_empty() && !run.args.allow_config_change {
            bail!(
                "--resume: the config differs from the one run {} was trained with: {} (fix: resume with the run's \
                 own config, {}, or pass --allow-config-change to go on with this one)",
                run.dir.display(),
                changes.join(", "),
                run.dir.join("config.toml").display()
            );
        }
        if !changes.is_empty() {
            tracing::warn!("--allow-config-change: the resumed run goes on with {}", changes.join(", "));
        }
    }
    write_config(&run.dir, &run.resolved)
}

/// Replaces a `:0` port by a free one on the same host (the OS picks it, then the listener releases it).
fn resolve_port(endpoint: &str) -> Result<String> {
    let Some((proto, hostport)) = endpoint.split_once('/') else { return Ok(endpoint.to_owned()) };
    if !["tcp", "tls"].contains(&proto) {
        return Ok(endpoint.to_owned());
    }
    let Some(host) = hostport.strip_suffix(":0") else { return Ok(endpoint.to_owned()) };
    let listener = std::net::TcpListener::bind(format!("{host}:0"))
        .with_context(|| format!("finding a free port for listen endpoint {endpoint}"))?;
    let port = listener.local_addr().context("reading the free port")?.port();
    Ok(format!("{proto}/{host}:{port}"))
}

/// The run folder: the given one, the newest of this preset, model and seed under `run.dir` on
/// `--resume`, or a new one.
fn run_folder(config: &Config, args: &TrainArgs) -> Result<PathBuf> {
    if let Some(dir) = &args.run_dir {
        return Ok(dir.clone());
    }
    let prefix = format!("{}__{}__{}__", config.preset.name(), config.model.kind.name(), config.run.seed);
    if args.resume {
        let mut found: Vec<PathBuf> = std::fs::read_dir(&config.run.dir)
            .with_context(|| format!("--resume: reading run folder {}", config.run.dir.display()))?
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .map(|e| e.path())
            .collect();
        found.sort();
        return found.pop().with_context(|| {
            format!("--resume: no run {prefix}* under {} (fix: pass --run-dir)", config.run.dir.display())
        });
    }
    Ok(config.run.dir.join(format!("{prefix}{}", unix_secs())))
}

/// Seconds since the Unix epoch: the suffix that makes a new run folder's name unique.
fn unix_secs() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// A learner restarted on a host whose clock is an hour behind still moves the epoch up: past the
    /// checkpoint's epoch, and past an incarnation that crashed before its first checkpoint (recorded in
    /// the run folder only); a clock that is ahead again gives its own reading.
    #[test]
    fn the_epoch_moves_up_across_restarts_with_a_clock_an_hour_behind() {
        let dir = tempfile::tempdir().unwrap();
        let now = UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        let hour_behind = now - Duration::from_secs(3600);
        let first = next_epoch(dir.path(), 0, now).unwrap();
        assert_eq!(first, 1_800_000_000 * 1_000_000_000);
        // Restarted from a checkpoint the first incarnation wrote, on a host an hour behind.
        let second = next_epoch(dir.path(), first, hour_behind).unwrap();
        assert_eq!(second, first + 1);
        // It crashed before its first checkpoint: the next start resumes the first's checkpoint again,
        // and only the run folder's record knows of the second.
        let third = next_epoch(dir.path(), first, hour_behind).unwrap();
        assert_eq!(third, second + 1);
        let read = |d: &Path| std::fs::read_to_string(d.join(EPOCH_FILE)).unwrap().trim().parse::<u64>();
        assert_eq!(read(dir.path()).unwrap(), third);
        // The actors (running `third`) follow only higher epochs: a fresh folder on the slow host would
        // not do, which is why the record lives in the run folder with the checkpoints.
        let fresh = tempfile::tempdir().unwrap();
        assert!(next_epoch(fresh.path(), 0, hour_behind).unwrap() < third);
        // A clock ahead of everything recorded is taken as it is.
        let later = now + Duration::from_secs(60);
        assert_eq!(next_epoch(dir.path(), third, later).unwrap(), first + 60 * 1_000_000_000);
        // A damaged record stops the learner, naming the file and the fix.
        std::fs::write(dir.path().join(EPOCH_FILE), "garbage").unwrap();
        let e = format!("{:#}", next_epoch(dir.path(), 0, now).unwrap_err());
        assert!(e.contains(EPOCH_FILE) && e.contains("garbage") && e.contains("fix:"), "{e}");
    }

    #[test]
    fn port_zero_becomes_a_free_port_and_others_stay() {
        let e = resolve_port("tcp/127.0.0.1:0").unwrap();
        let port: u16 = e.strip_prefix("tcp/127.0.0.1:").unwrap().parse().unwrap();
        assert_ne!(port, 0);
        assert_eq!(resolve_port("tcp/127.0.0.1:7447").unwrap(), "tcp/127.0.0.1:7447");
        assert_eq!(resolve_port("udp/127.0.0.1:0").unwrap(), "udp/127.0.0.1:0");
    }

    #[test]
    fn run_folders_are_named_by_preset_model_seed_and_resume_finds_the_newest() {
        let tmp = tempfile::tempdir().unwrap();
        let mut config = Config::preset(omt_common::config::Preset::Quick);
        config.run.dir = tmp.path().to_owned();
        config.run.seed = 3;
        let new = run_folder(&config, &TrainArgs::default()).unwrap();
        let name = new.file_name().unwrap().to_string_lossy().into_owned();
        assert!(name.starts_with("quick__omt__3__"), "{name}");
        let resume = TrainArgs { resume: true, ..TrainArgs::default() };
        assert!(run_folder(&config, &resume).is_err(), "nothing to resume yet");
        for t in ["quick__omt__3__100", "quick__omt__3__200", "quick__omt__4__300"] {
            std::fs::create_dir(tmp.path().join(t)).unwrap();
        }
        assert_eq!(run_folder(&config, &resume).unwrap(), tmp.path().join("quick__omt__3__200"));
        let given = TrainArgs { run_dir: Some("/x".into()), resume: true, ..TrainArgs::default() };
        assert_eq!(run_folder(&config, &given).unwrap(), PathBuf::from("/x"));
    }
}
