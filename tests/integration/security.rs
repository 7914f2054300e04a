//! Who may talk to sweep's servers: loopback freely; beyond it, TLS and the
//! shared token, unless `--insecure`; a missing or wrong token is
//! UNAUTHENTICATED; actors and learners agree over TLS with a token.

use crate::{Reaped, path_str, start_server, start_server_saying, wait};
use proto::v1;
use proto::v1::policy_client::PolicyClient;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

const TOKEN: &str = "test-token-0123456789abcdef";

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_sweep-under-test")
}

#[test]
fn a_learner_beyond_loopback_needs_tls_and_a_token_or_insecure() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let listen = "0.0.0.0:0";
    let out = Command::new(exe())
        .args(["learner", "--listen", listen, "--episodes", "8"])
        .args(["--run-dir", path_str(&run)])
        .env_remove("SWEEP_TOKEN")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(64));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("--listen {listen} is not a loopback address"))
            && err.contains("TLS (--tls-cert and --tls-key)")
            && err.contains("--insecure"),
        "{err}"
    );
    assert!(!run.exists(), "a refused learner writes nothing");

    // Reaped: killed when the test lets go of it, even if an assertion fails
    // (with no actors it would wait for them for ever).
    let (_learner, _, said) = start_server_saying(
        Command::new(exe())
            .args([
                "learner",
                "--listen",
                listen,
                "--episodes",
                "8",
                "--insecure",
            ])
            .args(["--run-dir", path_str(&run)])
            .env_remove("SWEEP_TOKEN")
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null()),
    );
    assert!(
        said.contains("warning: serving") && said.contains("--insecure"),
        "{said}"
    );
}

/// TLS material from the project's own script (a CA and a server
/// certificate it signed), or why it cannot be made here.
struct Material {
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
}

fn certificate(dir: &Path) -> Result<Material, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/local/make-certs.sh");
    let out = Command::new("bash")
        .arg(&script)
        .arg(dir)
        .env("LC_ALL", "C")
        .output()
        .map_err(|e| format!("{}: {e}", script.display()))?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    Ok(Material {
        ca: dir.join("ca.pem"),
        cert: dir.join("server.pem"),
        key: dir.join("server.key"),
    })
}

async fn tls_channel(port: u16, ca: &Path) -> Channel {
    let tls =
        ClientTlsConfig::new().ca_certificate(Certificate::from_pem(std::fs::read(ca).unwrap()));
    let ep = Channel::from_shared(format!("https://127.0.0.1:{port}"))
        .unwrap()
        .tls_config(tls)
        .unwrap();
    let start = Instant::now();
    loop {
        match ep.connect().await {
            Ok(c) => return c,
            Err(e) if start.elapsed() < Duration::from_secs(20) => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => panic!("no TLS server on {port}: {e:?}"),
        }
    }
}

fn act_request(token: Option<&str>) -> tonic::Request<v1::ActRequest> {
    let mut r = tonic::Request::new(v1::ActRequest {
        observation: Some(v1::Observation {
            cells: vec![-1; 81],
            time: 0.0,
        }),
    });
    if let Some(t) = token {
        r.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    r
}

#[test]
fn tls_and_the_token_guard_serve_and_training() {
    let dir = tempfile::tempdir().unwrap();
    let Material { ca, cert, key } = match certificate(dir.path()) {
        Ok(m) => m,
        Err(why) => {
            crate::skip_unless_required("cannot make a test certificate with openssl", &why);
            return;
        }
    };
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).unwrap();
    let tls_args = |c: &mut Command| {
        c.args(["--tls-cert", path_str(&cert), "--tls-key", path_str(&key)])
            .args(["--token-file", path_str(&token_file)])
            .env_remove("SWEEP_TOKEN");
    };

    // sweep serve on every address, with TLS and the token.
    let ckpt = dir.path().join("ckpt");
    std::fs::create_dir_all(&ckpt).unwrap();
    std::fs::write(
        ckpt.join("weights.sweepnet"),
        shared::model::encode(
            &shared::model::PaperMlp::init(1).into(),
            shared::model::ObsLayout::paper(shared::View::Egocentric),
            9,
        ),
    )
    .unwrap();
    let mut cmd = Command::new(exe());
    cmd.args(["serve", "--checkpoint", path_str(&ckpt)])
        .args(["--listen", "0.0.0.0:0"]);
    tls_args(&mut cmd);
    let (serve, addr) = start_server(&mut cmd);
    let port = addr.port();
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async {
            let ch = tls_channel(port, &ca).await;
            let mut c = PolicyClient::new(ch.clone());
            let e = c.act(act_request(None)).await.unwrap_err();
            assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
            assert!(e.message().contains("missing token"));
            let e = c
                .act(act_request(Some("test-token-0123456789abcdeX")))
                .await
                .unwrap_err();
            assert_eq!(
                (e.code(), e.message()),
                (Code::Unauthenticated, "wrong token")
            );
            let r = c.act(act_request(Some(TOKEN))).await.unwrap().into_inner();
            assert_eq!(r.weights_version, 9);
            // Health answers probes without the token.
            let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
            h.check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await
            .unwrap();
            // In the clear, nothing is answered (an error, or no answer at all).
            let plain = Channel::from_shared(format!("http://127.0.0.1:{port}"))
                .unwrap()
                .timeout(Duration::from_secs(2))
                .connect_timeout(Duration::from_secs(2));
            let call = async {
                let ch = plain.connect().await.ok()?;
                PolicyClient::new(ch)
                    .act(act_request(Some(TOKEN)))
                    .await
                    .ok()
            };
            let answer = tokio::time::timeout(Duration::from_secs(5), call).await;
            assert!(!matches!(answer, Ok(Some(_))), "answered in the clear");
        });
    drop(serve);

    // A learner with TLS and a token trains with the actor it starts
    // (which reaches it over loopback with the token) and with one from
    // outside (which must present the token and trust the certificate).
    let run = dir.path().join("run");
    let mut cmd = Command::new(exe());
    // Episodes enough that the outside actor joins before the run is over.
    cmd.args(["train", "--episodes", "48", "--seed", "2", "--actors", "1"])
        .args(["--transport", "grpc", "--listen", "0.0.0.0:0"])
        .args(["--run-dir", path_str(&run)])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null());
    tls_args(&mut cmd);
    let (mut learner, addr) = start_server(&mut cmd);
    let url = format!("https://127.0.0.1:{}", addr.port());
    // Started first, beside the learner's own actor: were it to wait for the
    // refused one, the run could be over before it joined.
    let joined = Reaped::new(
        Command::new(exe())
            .args(["actor", "--learner", &url, "--tls-ca", path_str(&ca)])
            .args(["--token-file", path_str(&token_file), "--retry-for", "30"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let refused = Command::new(exe())
        .args(["actor", "--learner", &url, "--tls-ca", path_str(&ca)])
        .args(["--retry-for", "30"])
        .env_remove("SWEEP_TOKEN")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("Unauthenticated"),
        "{err}"
    );
    let joined = joined.output();
    assert!(
        joined.status.success(),
        "{}",
        String::from_utf8_lossy(&joined.stderr)
    );
    // It got in and trained the run: over TLS, with the token.
    let sent: u64 = String::from_utf8_lossy(&joined.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["sent_transitions"].as_u64())
        .sum();
    assert!(sent > 0, "the outside actor sent nothing");
    let status = wait(&mut learner, Duration::from_secs(120));
    assert!(status.success());
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let sessions = metrics.matches("\"kind\":\"actor_session\"").count();
    assert!(sessions >= 1, "the learner's own actor ran: {metrics}");
    assert!(run.join("checkpoints/final/weights.sweepnet").exists());
}

#[test]
fn learner_sh_leaves_an_unresumable_run_in_place_when_its_flags_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    if let Err(why) = certificate(&certs) {
        crate::skip_unless_required("cannot make a test certificate with openssl", &why);
        return;
    }
    // A run that saved no resume state: its configuration alone.
    let run = dir.path().join("run");
    std::fs::create_dir(&run).unwrap();
    let config = Command::new(exe())
        .args(["learner", "--dry-run", "--episodes", "5"])
        .output()
        .unwrap();
    assert!(config.status.success());
    std::fs::write(run.join("config.toml"), &config.stdout).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/local/learner.sh");
    let out = Command::new("bash")
        .arg(&script)
        .args(["127.0.0.1:0", path_str(&certs), path_str(&run)])
        .args(["--episodes", "0"])
        .env("SWEEP", exe())
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    // Before, the run was moved aside first, and then sweep refused the flag.
    assert_eq!(out.status.code(), Some(64), "{said}");
    assert!(said.contains("episodes must be at least 1"), "{said}");
    assert_eq!(
        std::fs::read(run.join("config.toml")).unwrap(),
        config.stdout
    );
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !names.iter().any(|n| n.contains("unresumable")),
        "{names:?}"
    );
}
