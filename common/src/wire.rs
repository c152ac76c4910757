//! What crosses between prc-learner and prc-actor: iceoryx2 service names (namespaced by run), message
//! types, the transition row layout, and the one place that opens the services with their shared settings.
//!
//! Services of a run `R` (all under `prc/R/`):
//! - `transitions` (pub/sub, `[f32]` rows + [`BatchHeader`]): actors → learner, lossless (no overflow,
//!   publishers retry until delivered), written straight into loaned samples.
//! - `weights` (pub/sub, `[f32]` + [`WeightsHeader`], history 1): learner → actors, newest version wins.
//! - `status` (pub/sub, [`LearnerStatus`], history 1): learner → actors: rate limit, PPO round, stop.
//! - `config` (pub/sub, `[u8]` rkyv archive of [`ActorConfig`], history 1): what an actor runs.
//! - `wake-learner`, `wake-actors` (events): wake-ups instead of busy polling.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

type PortFactory<T, H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, H>;

use crate::error::WireError;

/// Most actors one learner serves.
pub const MAX_ACTORS: usize = 32;

/// Header of a transitions message: `rows` rows of `stride` f32 each follow.
#[derive(Default, Debug, Clone, Copy, ZeroCopySend)]
#[type_name("prc::BatchHeader")]
#[repr(C)]
pub struct BatchHeader {
    pub actor_id: u32,
    /// Distinguishes a restarted actor from its predecessor (its process id).
    pub incarnation: u32,
    /// 0 for the hello message, then 1, 2, … per incarnation: gaps reveal loss.
    pub seq: u64,
    /// The policy version that chose these actions.
    pub policy_version: u64,
    /// Env steps this incarnation has taken, after this batch.
    pub actor_env_steps: u64,
    pub rows: u32,
    pub stride: u32,
}

#[derive(Default, Debug, Clone, Copy, ZeroCopySend)]
#[type_name("prc::WeightsHeader")]
#[repr(C)]
pub struct WeightsHeader {
    pub version: u64,
    pub num_params: u64,
}

#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("prc::LearnerStatus")]
#[repr(C)]
pub struct LearnerStatus {
    /// Counts status messages; lets actors see that the learner is alive and progressing.
    pub sequence: u64,
    pub updates: u64,
    /// SAC rate limit: env steps each actor id may have taken so far, all its incarnations and the run
    /// before a resume together (u64::MAX: unlimited).
    pub allowed_steps_per_actor: u64,
    /// PPO: the policy version of the round being collected (actors collect once per version).
    pub round_version: u64,
    /// Non-zero: actors finish and exit.
    pub stop: u32,
    pub num_actors: u32,
    /// Handshake: the incarnation whose hello the learner has seen, per actor id.
    pub connected: [u32; MAX_ACTORS],
    /// Env steps per actor id that count towards its allowance and warm-up before the incarnation that
    /// is connected now: its predecessors' delivered rows and its share of the run before a resume.
    pub base_steps: [u64; MAX_ACTORS],
    /// SAC lockstep: the weights version the actor must hold to take a step after the warm-up (the
    /// allowance then ends where the learner publishes the next); 0 otherwise.
    pub lockstep_version: u64,
    /// SAC lockstep: the rows all actors together may have stepped, counted in the learner's order
    /// (vector steps taken round-robin by actor id, [`lockstep_position`]); u64::MAX otherwise.
    pub lockstep_rows: u64,
}

impl Default for LearnerStatus {
    fn default() -> Self {
        LearnerStatus {
            sequence: 0,
            updates: 0,
            allowed_steps_per_actor: 0,
            round_version: 0,
            stop: 0,
            num_actors: 0,
            connected: [0; MAX_ACTORS],
            base_steps: [0; MAX_ACTORS],
            lockstep_version: 0,
            lockstep_rows: u64::MAX,
        }
    }
}

/// Lockstep's order of rows: vector steps taken round-robin by actor id (`actors` of them, `envs` rows
/// per vector step). The position in that order of the vector step an actor starts after `local` rows of
/// its own.
pub fn lockstep_position(local: u64, actor: u64, actors: u64, envs: u64) -> u64 {
    ((local / envs) * actors + actor) * envs
}

/// The rows of `actor` among the first `rows` rows of lockstep's order: where each actor stands when the
/// learner has taken that many (a resumed run's actors start there).
pub fn lockstep_rows_of(rows: u64, actor: u64, actors: u64, envs: u64) -> u64 {
    let cycle = actors * envs;
    let within = (rows % cycle).saturating_sub(actor * envs).min(envs);
    (rows / cycle) * envs + within
}

/// Which learner the actors feed (`"sac"`, `"ppo"` in a run's config).
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    rkyv::Archive,
    rkyv::Serialize,
    rkyv::Deserialize,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    Sac,
    Ppo,
}

impl Algo {
    pub fn name(self) -> &'static str {
        match self {
            Algo::Sac => "sac",
            Algo::Ppo => "ppo",
        }
    }
}

/// Everything an actor needs to run, published by the learner as an rkyv archive.
#[derive(Clone, Debug, PartialEq, rkyv::Archive, rkyv::Serialize, rkyv::Deserialize)]
pub struct ActorConfig {
    /// Format version of this message; an actor of another version refuses it.
    pub wire_version: u32,
    pub run_id: String,
    pub env: String,
    pub algo: Algo,
    pub num_actors: u32,
    pub envs_per_actor: u32,
    pub seed: u64,
    /// Policy network shape as JSON ([`crate::nets::MlpSpec`]).
    pub policy_spec_json: String,
    /// Agent actions are a' ∈ [-action_scale, action_scale]^N (1 for the unconstrained agent).
    pub action_scale: f32,
    /// Vector steps per transitions message.
    pub vector_steps_per_message: u32,
    /// SAC: each actor's uniform-random warm-up steps before it uses the policy.
    pub warmup_steps_per_actor: u64,
    /// PPO: vector steps per actor per round.
    pub ppo_steps_per_round: u32,
    /// Process id of the learner: actors exit when it is gone.
    pub learner_pid: u32,
    /// PRC: the frozen deterministic clone π_b⁰ (safetensors); empty for the unconstrained agent.
    /// The agent's box radius is `action_scale`.
    pub clone_path: String,
    /// The frozen reward model û (safetensors) the transitions are rewarded with; empty: the env reward.
    pub reward_model_path: String,
    /// Added to û for the RL reward (see `PrcSettings::reward_offset` in the learner).
    pub reward_offset: f32,
}

pub const WIRE_VERSION: u32 = 6;

impl ActorConfig {
    pub fn to_bytes(&self) -> Vec<u8> {
        rkyv::to_bytes::<rkyv::rancor::Error>(self)
            .expect("serialising a config cannot fail")
            .to_vec()
    }

    /// Validates and deserialises an archive (copied to aligned memory first: shared memory gives no
    /// alignment promise for a byte slice).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, WireError> {
        let mut aligned = rkyv::util::AlignedVec::<16>::with_capacity(bytes.len());
        aligned.extend_from_slice(bytes);
        let config = rkyv::from_bytes::<ActorConfig, rkyv::rancor::Error>(&aligned)
            .map_err(|e| WireError::BadConfig(e.to_string()))?;
        if config.wire_version != WIRE_VERSION {
            return Err(WireError::BadConfig(format!(
                "wire version {} from the learner, this actor speaks {}",
                config.wire_version, WIRE_VERSION
            )));
        }
        Ok(config)
    }
}

/// Column layout of one transition row (f32):
/// `obs[o] | action[a] | reward | true_reward | next_obs[o] | terminated | truncated | log_prob |
///  env_index | episode_true_return | episode_learned_return | episode_length`.
/// `action` is the agent's own action a'; `reward` is what the learner trains on (the env's reward or
/// the learned û); `true_reward` travels for evaluation only. Episode columns are valid where the
/// episode ended (terminated or truncated).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RowLayout {
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl RowLayout {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        RowLayout { obs_dim, act_dim }
    }
    pub fn obs(&self) -> usize {
        0
    }
    pub fn action(&self) -> usize {
        self.obs_dim
    }
    pub fn reward(&self) -> usize {
        self.obs_dim + self.act_dim
    }
    pub fn true_reward(&self) -> usize {
        self.reward() + 1
    }
    pub fn next_obs(&self) -> usize {
        self.reward() + 2
    }
    pub fn terminated(&self) -> usize {
        self.next_obs() + self.obs_dim
    }
    pub fn truncated(&self) -> usize {
        self.terminated() + 1
    }
    pub fn log_prob(&self) -> usize {
        self.terminated() + 2
    }
    pub fn env_index(&self) -> usize {
        self.terminated() + 3
    }
    pub fn episode_true_return(&self) -> usize {
        self.terminated() + 4
    }
    pub fn episode_learned_return(&self) -> usize {
        self.terminated() + 5
    }
    pub fn episode_length(&self) -> usize {
        self.terminated() + 6
    }
    pub fn stride(&self) -> usize {
        self.terminated() + 7
    }
}

pub type TransitionPublisher = Publisher<ipc::Service, [f32], BatchHeader>;
pub type TransitionSubscriber = Subscriber<ipc::Service, [f32], BatchHeader>;
pub type WeightsPublisher = Publisher<ipc::Service, [f32], WeightsHeader>;
pub type WeightsSubscriber = Subscriber<ipc::Service, [f32], WeightsHeader>;
pub type StatusPublisher = Publisher<ipc::Service, LearnerStatus, ()>;
pub type StatusSubscriber = Subscriber<ipc::Service, LearnerStatus, ()>;
pub type ConfigPublisher = Publisher<ipc::Service, [u8], ()>;
pub type ConfigSubscriber = Subscriber<ipc::Service, [u8], ()>;

/// Per-connection buffer of the transitions service, in messages.
const TRANSITION_BUFFER: usize = 64;

/// Opens a service that delivers only the newest value: history 1 (a late subscriber gets it at once),
/// buffer 1, overwrite on. (A macro because iceoryx2 opens slice and sized payloads through different
/// impls.)
macro_rules! latest_service {
    ($wire:expr, $what:expr, $payload:ty, $header:ty) => {{
        let name = $wire.service_name($what)?;
        $wire
            .node
            .service_builder(&name)
            .publish_subscribe::<$payload>()
            .user_header::<$header>()
            .max_publishers(1)
            .max_subscribers(MAX_ACTORS * 2 + 2)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| ipc_err("open", name.as_str(), e))?
    }};
}

/// The prefix of this user's iceoryx2 files (shared memory under `/dev/shm`, files under `/tmp/iceoryx2`).
pub fn iceoryx2_prefix() -> String {
    // SAFETY: geteuid has no preconditions.
    format!("prc{}_", unsafe { libc::geteuid() })
}

/// iceoryx2 creates its node-counter segment world-writable (it is meant to be shared host-wide); under
/// our per-user prefix nobody else needs it, so it is made owner-only like every other segment.
fn restrict_global_segment(prefix: &str) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(prefix)
            && name.ends_with(".global_mgmt")
            && let Ok(m) = e.metadata()
            && m.uid() == me
            && m.mode() & 0o077 != 0
        {
            let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// A run's iceoryx2 node and the names of its services.
pub struct Wire {
    pub node: Node<ipc::Service>,
    pub run_id: String,
}

fn ipc_err(what: &'static str, service: &str, e: impl std::fmt::Debug) -> WireError {
    WireError::Ipc {
        what,
        service: service.to_string(),
        reason: format!("{e:?}"),
    }
}

impl Wire {
    /// A node for this process. Signal handling stays with the application (the learner handles
    /// SIGINT/SIGTERM itself), and stale resources of dead nodes are removed first.
    pub fn new(run_id: &str, node_name: &str) -> Result<Self, WireError> {
        set_log_level(LogLevel::Error);
        let name = NodeName::new(node_name).map_err(|e| ipc_err("node name", node_name, e))?;
        // A per-user prefix for every iceoryx2 file: no other user's processes share (or can tamper with)
        // any of ours, the host-wide node counter included.
        let prefix = iceoryx2_prefix();
        let mut config = Config::global_config().clone();
        config.global.prefix =
            FileName::new(prefix.as_bytes()).map_err(|e| ipc_err("config prefix", &prefix, e))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| ipc_err("node creation", node_name, e))?;
        restrict_global_segment(&prefix);
        let _ = node.try_cleanup_dead_nodes();
        Ok(Wire {
            node,
            run_id: run_id.to_string(),
        })
    }

    pub fn service_name(&self, what: &str) -> Result<ServiceName, WireError> {
        let full = format!("prc/{}/{}", self.run_id, what);
        ServiceName::new(&full).map_err(|e| ipc_err("service name", &full, e))
    }

    fn transitions_service(&self) -> Result<PortFactory<[f32], BatchHeader>, WireError> {
        let name = self.service_name("transitions")?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[f32]>()
            .user_header::<BatchHeader>()
            .max_publishers(MAX_ACTORS * 2)
            .max_subscribers(2)
            .history_size(0)
            .subscriber_max_buffer_size(TRANSITION_BUFFER)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| ipc_err("open transitions", name.as_str(), e))
    }

    /// Transitions publisher with room for messages of `max_floats` values. It never overwrites: when the
    /// learner's buffer is full it retries until there is room.
    pub fn transition_publisher(
        &self,
        max_floats: usize,
    ) -> Result<TransitionPublisher, WireError> {
        self.transitions_service()?
            .publisher_builder()
            .initial_max_slice_len(max_floats)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| ipc_err("create publisher", "transitions", e))
    }

    pub fn transition_subscriber(&self) -> Result<TransitionSubscriber, WireError> {
        self.transitions_service()?
            .subscriber_builder()
            .buffer_size(TRANSITION_BUFFER)
            .create()
            .map_err(|e| ipc_err("create subscriber", "transitions", e))
    }

    pub fn weights_publisher(&self, num_params: usize) -> Result<WeightsPublisher, WireError> {
        latest_service!(self, "weights", [f32], WeightsHeader)
            .publisher_builder()
            .initial_max_slice_len(num_params)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| ipc_err("create publisher", "weights", e))
    }

    pub fn weights_subscriber(&self) -> Result<WeightsSubscriber, WireError> {
        latest_service!(self, "weights", [f32], WeightsHeader)
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_err("create subscriber", "weights", e))
    }

    pub fn status_publisher(&self) -> Result<StatusPublisher, WireError> {
        latest_service!(self, "status", LearnerStatus, ())
            .publisher_builder()
            .create()
            .map_err(|e| ipc_err("create publisher", "status", e))
    }

    pub fn status_subscriber(&self) -> Result<StatusSubscriber, WireError> {
        latest_service!(self, "status", LearnerStatus, ())
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_err("create subscriber", "status", e))
    }

    pub fn config_publisher(&self, max_bytes: usize) -> Result<ConfigPublisher, WireError> {
        latest_service!(self, "config", [u8], ())
            .publisher_builder()
            .initial_max_slice_len(max_bytes)
            .create()
            .map_err(|e| ipc_err("create publisher", "config", e))
    }

    pub fn config_subscriber(&self) -> Result<ConfigSubscriber, WireError> {
        latest_service!(self, "config", [u8], ())
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_err("create subscriber", "config", e))
    }

    fn event(
        &self,
        what: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, WireError> {
        let name = self.service_name(what)?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(MAX_ACTORS * 2 + 2)
            .max_listeners(MAX_ACTORS * 2 + 2)
            .open_or_create()
            .map_err(|e| ipc_err("open event", name.as_str(), e))
    }

    pub fn notifier(&self, what: &str) -> Result<Notifier<ipc::Service>, WireError> {
        self.event(what)?
            .notifier_builder()
            .create()
            .map_err(|e| ipc_err("create notifier", what, e))
    }

    pub fn listener(&self, what: &str) -> Result<Listener<ipc::Service>, WireError> {
        self.event(what)?
            .listener_builder()
            .create()
            .map_err(|e| ipc_err("create listener", what, e))
    }
}

/// Waits on a listener for at most `timeout`, draining all pending wake-ups.
pub fn wait(listener: &Listener<ipc::Service>, timeout: Duration) {
    let _ = listener.timed_wait(|_| {}, timeout);
    let _ = listener.try_wait(|_| {});
}

/// The namespace of a run: its directory name plus a hash of its absolute path, so that two runs with the
/// same name in different places never share services. Only `[A-Za-z0-9_-]` survives.
pub fn run_id_for(run_dir: &std::path::Path) -> String {
    let abs = std::fs::canonicalize(run_dir).unwrap_or_else(|_| run_dir.to_path_buf());
    let name: String = abs
        .file_name()
        .map(|n| {
            n.to_string_lossy()
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '-' {
                        c
                    } else {
                        '_'
                    }
                })
                .collect()
        })
        .unwrap_or_default();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in abs.to_string_lossy().bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    let short: String = name.chars().take(40).collect();
    format!("{short}-{:08x}", h as u32)
}

/// True while process `pid` exists.
pub fn process_alive(pid: u32) -> bool {
    // SAFETY: kill with signal 0 only checks for existence and permission.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lockstep_order_takes_vector_steps_round_robin() {
        // Two actors of three envs: actor 0's rows 0..3, actor 1's 0..3, actor 0's 3..6, ...
        assert_eq!(lockstep_position(0, 0, 2, 3), 0);
        assert_eq!(lockstep_position(0, 1, 2, 3), 3);
        assert_eq!(lockstep_position(3, 0, 2, 3), 6);
        assert_eq!(lockstep_position(6, 1, 2, 3), 15);
        // Where each stands after 7 rows: actor 0 has 4 (its second step begun), actor 1 has 3.
        assert_eq!(lockstep_rows_of(7, 0, 2, 3), 4);
        assert_eq!(lockstep_rows_of(7, 1, 2, 3), 3);
        for rows in 0..40 {
            let all: u64 = (0..2).map(|a| lockstep_rows_of(rows, a, 2, 3)).sum();
            assert_eq!(all, rows);
        }
        // One actor: its own count.
        assert_eq!(lockstep_rows_of(17, 0, 1, 4), 17);
        assert_eq!(lockstep_position(17, 0, 1, 4), 16);
    }

    #[test]
    fn row_layout_is_dense_and_ordered() {
        let l = RowLayout::new(11, 3);
        assert_eq!(l.action(), 11);
        assert_eq!(l.reward(), 14);
        assert_eq!(l.next_obs(), 16);
        assert_eq!(l.terminated(), 27);
        assert_eq!(l.stride(), 34);
    }

    #[test]
    fn config_round_trips_and_rejects_garbage() {
        let c = ActorConfig {
            wire_version: WIRE_VERSION,
            run_id: "r-1".into(),
            env: "hopper-v5".into(),
            algo: Algo::Ppo,
            num_actors: 2,
            envs_per_actor: 4,
            seed: 9,
            policy_spec_json: "{}".into(),
            action_scale: 0.2,
            vector_steps_per_message: 8,
            warmup_steps_per_actor: 100,
            ppo_steps_per_round: 256,
            learner_pid: 1,
            clone_path: "/runs/x/models/clone.safetensors".into(),
            reward_model_path: String::new(),
            reward_offset: 0.0,
        };
        assert_eq!(ActorConfig::from_bytes(&c.to_bytes()).unwrap(), c);
        assert!(ActorConfig::from_bytes(&[1, 2, 3, 4, 5]).is_err());
        let mut other = c.clone();
        other.wire_version = 99;
        assert!(
            ActorConfig::from_bytes(&other.to_bytes())
                .unwrap_err()
                .to_string()
                .contains("wire version 99")
        );
    }

    #[test]
    fn run_ids_differ_by_path() {
        let a = run_id_for(std::path::Path::new("/tmp/x/run one"));
        let b = run_id_for(std::path::Path::new("/tmp/y/run one"));
        assert!(a.starts_with("run_one-") && b.starts_with("run_one-") && a != b);
        assert!(process_alive(std::process::id()));
    }
}
