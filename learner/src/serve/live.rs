//! The network the Policy service answers with, kept current: reloaded when
//! its checkpoint file is replaced, or taken from a training learner's
//! publications.

use super::hub::Published;
use crate::agent_spec::{AgentSpecError, load_weights, weights_file};
use shared::model::{Network, ObsLayout, PaperMlp, decode};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, SystemTime};
use tokio::sync::watch;

/// A network ready to answer, with what it is.
#[derive(Debug)]
pub struct Served {
    pub net: Network,
    pub layout: ObsLayout,
    pub version: u64,
    /// A checkpoint path, or "training".
    pub source: String,
}

/// The current network; every call reads it once, at its start.
pub type ServedRx = watch::Receiver<Arc<Served>>;

/// Reads and decodes a checkpoint; the error names the file.
pub fn load(path: &Path) -> Result<Served, AgentSpecError> {
    let (_, header, net) = load_weights(path)?;
    Ok(Served {
        net,
        layout: header.layout,
        version: header.version,
        source: path.display().to_string(),
    })
}

/// What tells a replaced file apart: a rename gives a new inode, a copy
/// over it a new length or modification time.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Stamp {
    modified: Option<SystemTime>,
    len: u64,
    inode: u64,
}

fn stamp(file: &Path) -> Option<Stamp> {
    let m = std::fs::metadata(file).ok()?;
    #[cfg(unix)]
    let inode = std::os::unix::fs::MetadataExt::ino(&m);
    #[cfg(not(unix))]
    let inode = 0;
    Some(Stamp {
        modified: m.modified().ok(),
        len: m.len(),
        inode,
    })
}

/// Serves the checkpoint at `path`, checking it for a replacement every
/// `every`. A replacement that does not decode (half copied, corrupt) is
/// logged and the current network kept; it is tried again until it does.
///
/// The counter it returns counts the replacements read and kept out.
pub fn watch_checkpoint(
    path: &Path,
    every: Duration,
) -> anyhow::Result<(ServedRx, Arc<std::sync::atomic::AtomicU64>)> {
    let refused = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let counted = refused.clone();
    let file = weights_file(path);
    let mut seen = stamp(&file);
    let first = load(path)?;
    tracing::info!(path = %file.display(), version = first.version, layout = %first.layout, "serving");
    let (layout, kind) = (first.layout, first.net.kind());
    let (tx, rx) = watch::channel(Arc::new(first));
    let path = path.to_path_buf();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last_error = String::new();
        // A broken file is read again at every tick (it may be a copy still
        // under way) but counted once as it stands.
        let mut refused_stamp = None;
        loop {
            tick.tick().await;
            if tx.is_closed() {
                return;
            }
            let now = stamp(&file);
            if now.is_none() || now == seen {
                continue;
            }
            // Answers keep their meaning: a network of another layout or
            // kind would read the same queries otherwise. Such a file is
            // whole, so it is read again only once it is replaced.
            let loaded = load(&path).map_err(anyhow::Error::from).and_then(|s| {
                if (s.layout, s.net.kind()) == (layout, kind) {
                    return Ok(s);
                }
                seen.clone_from(&now);
                Err(anyhow::anyhow!(
                    "{}: the new network takes {} ({:?}), the one served {} ({:?}); \
                     restart sweep serve to serve it",
                    file.display(),
                    s.layout,
                    s.net.kind(),
                    layout,
                    kind
                ))
            });
            match loaded {
                Ok(s) => {
                    tracing::info!(path = %file.display(), version = s.version, "reloaded the checkpoint");
                    seen = now;
                    last_error.clear();
                    tx.send_replace(Arc::new(s));
                }
                Err(e) => {
                    if refused_stamp != now {
                        counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        refused_stamp.clone_from(&now);
                    }
                    let e = format!("{e:#}");
                    if e != last_error {
                        tracing::warn!("keeping the current weights: {e}");
                        last_error = e;
                    }
                }
            }
        }
    });
    Ok((rx, refused))
}

/// Serves what a training learner publishes: each new weights version is
/// decoded once, when it arrives.
pub fn follow_training(mut published: watch::Receiver<Published>, layout: ObsLayout) -> ServedRx {
    let first = to_served(&published.borrow_and_update()).unwrap_or_else(|| Served {
        net: PaperMlp::init_for(&layout, 0).into(),
        layout,
        version: 0,
        source: "training".into(),
    });
    let (tx, rx) = watch::channel(Arc::new(first));
    tokio::spawn(async move {
        while published.changed().await.is_ok() {
            let version = tx.borrow().version;
            let next = {
                let p = published.borrow_and_update();
                if p.version == version {
                    continue;
                }
                to_served(&p)
            };
            if let Some(s) = next {
                tx.send_replace(Arc::new(s));
            }
        }
    });
    rx
}

fn to_served(p: &Published) -> Option<Served> {
    match decode(&p.weights) {
        Ok((header, net)) => Some(Served {
            net,
            layout: header.layout,
            version: header.version,
            source: "training".into(),
        }),
        Err(e) => {
            if !p.weights.is_empty() {
                tracing::error!(version = p.version, "published weights do not decode: {e}");
            }
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent_spec::WEIGHTS_FILE;
    use shared::model::{ObsLayout, PaperMlp, encode};

    fn write(path: &Path, seed: u64, version: u64) {
        write_view(path, seed, version, shared::View::Egocentric);
    }

    fn write_view(path: &Path, seed: u64, version: u64, view: shared::View) {
        let tmp = path.with_extension("tmp");
        std::fs::write(
            &tmp,
            encode(
                &PaperMlp::init(seed).into(),
                ObsLayout::paper(view),
                version,
            ),
        )
        .unwrap();
        std::fs::rename(tmp, path).unwrap();
    }

    async fn version_becomes(rx: &mut ServedRx, v: u64) {
        tokio::time::timeout(Duration::from_secs(5), rx.wait_for(|s| s.version == v))
            .await
            .expect("reloaded in time")
            .unwrap();
    }

    #[tokio::test]
    async fn a_replaced_checkpoint_is_served_and_a_broken_one_is_not() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join(WEIGHTS_FILE);
        write(&file, 1, 10);
        let (mut rx, refused) = watch_checkpoint(dir.path(), Duration::from_millis(20)).unwrap();
        assert_eq!(rx.borrow().version, 10);
        // Until the watcher has read (and refused) it: a fixed wait would pass
        // whether it had or not.
        let refused_once_more = |before: u64| {
            let refused = refused.clone();
            async move {
                let t = std::time::Instant::now();
                while refused.load(std::sync::atomic::Ordering::Relaxed) <= before {
                    assert!(t.elapsed() < Duration::from_secs(5), "never read");
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
            }
        };
        write(&file, 2, 11);
        version_becomes(&mut rx, 11).await;
        assert_eq!(rx.borrow().net, PaperMlp::init(2).into());
        // Half a file: the current weights stay.
        let good = std::fs::read(&file).unwrap();
        std::fs::write(&file, &good[..good.len() / 2]).unwrap();
        refused_once_more(0).await;
        assert_eq!(rx.borrow().version, 11);
        // Read again at each check, but counted once while it stays.
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert_eq!(refused.load(std::sync::atomic::Ordering::Relaxed), 1);
        // Finished copying: served.
        write(&file, 3, 12);
        version_becomes(&mut rx, 12).await;
        // A network of another layout would answer the same queries with
        // another meaning: the current one stays.
        let before = refused.load(std::sync::atomic::Ordering::Relaxed);
        write_view(&file, 4, 13, shared::View::Allocentric);
        refused_once_more(before).await;
        assert_eq!(rx.borrow().version, 12);
        write(&file, 5, 14);
        version_becomes(&mut rx, 14).await;
    }

    #[tokio::test]
    async fn training_publications_are_served_by_version() {
        let (tx, rx) = watch::channel(Published::default());
        let allo = ObsLayout::paper(shared::View::Allocentric);
        let mut served = follow_training(rx, allo);
        assert_eq!(served.borrow().layout, allo);
        let net = Network::from(PaperMlp::init(5));
        tx.send_replace(Published {
            version: 7,
            epsilon: 0.5,
            weights: encode(&net, ObsLayout::paper(shared::View::Allocentric), 7).into(),
            run_over: false,
        });
        version_becomes(&mut served, 7).await;
        assert_eq!(served.borrow().net, net);
        assert_eq!(served.borrow().source, "training");
    }
}
