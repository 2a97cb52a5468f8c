//! Tickets: the coordinator signs each fleet's part of each assignment (episode, fleet,
//! learner generation, seed, actor, expiry) with an Ed25519 key made at its start, and hands
//! the public key to each learner in the (mutually authenticated) registration reply. A
//! learner then takes an episode only with a valid, unexpired, unused ticket for its own
//! fleet, its current generation and the actor that pushes it, so an authenticated but rogue
//! actor cannot invent episodes it was not given (docs/security.md#tickets). A ticket also
//! carries the episode's budget for a private learner's `Act` (steps, rows per step), which
//! the coordinator derives from the scenario (docs/privacy.md#what-a-ticket-lets-an-actor-ask).

use std::collections::VecDeque;

use prost::Message;
use ring::signature::{ED25519, Ed25519KeyPair, KeyPair, UnparsedPublicKey};

use skysep_proto::v1;

/// Why a ticket is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TicketError {
    /// No ticket where one is required.
    #[error("no ticket: under TLS an episode needs the coordinator's ticket on its first chunk")]
    Missing,
    /// The claims do not decode.
    #[error("ticket claims do not decode: {0}")]
    Malformed(String),
    /// Signed by a key this learner has not (yet) been given.
    #[error(
        "ticket signed by a key this learner does not know (a coordinator it has not registered with yet)"
    )]
    UnknownKey,
    /// The signature does not verify.
    #[error("ticket signature does not verify")]
    BadSignature,
    /// The claims do not match the episode, fleet, generation or actor.
    #[error("ticket is for {0}")]
    Mismatch(String),
    /// Past its expiry.
    #[error("ticket expired {0} ms ago")]
    Expired(u64),
}

fn key_id(public: &[u8]) -> Vec<u8> {
    ring::digest::digest(&ring::digest::SHA256, public).as_ref()[..8].to_vec()
}

/// The coordinator's signing key.
pub struct TicketSigner {
    key: Ed25519KeyPair,
    key_id: Vec<u8>,
}

impl std::fmt::Debug for TicketSigner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TicketSigner")
            .field("key_id", &self.key_id)
            .finish_non_exhaustive()
    }
}

impl TicketSigner {
    /// A fresh random key.
    pub fn generate() -> Result<Self, String> {
        let rng = ring::rand::SystemRandom::new();
        let pkcs8 = Ed25519KeyPair::generate_pkcs8(&rng).map_err(|e| format!("ticket key: {e}"))?;
        let key =
            Ed25519KeyPair::from_pkcs8(pkcs8.as_ref()).map_err(|e| format!("ticket key: {e}"))?;
        let key_id = key_id(key.public_key().as_ref());
        Ok(Self { key, key_id })
    }

    /// The public key learners verify with.
    pub fn public_key(&self) -> Vec<u8> {
        self.key.public_key().as_ref().to_vec()
    }

    /// Signs `claims` (their `key_id` is set to this key's).
    pub fn sign(&self, mut claims: v1::TicketClaims) -> v1::Ticket {
        claims.key_id = self.key_id.clone();
        let bytes = claims.encode_to_vec();
        let signature = self.key.sign(&bytes).as_ref().to_vec();
        v1::Ticket {
            claims: bytes,
            signature,
        }
    }
}

/// The coordinator keys a learner accepts tickets of: the last few it was given (a restarted
/// coordinator has a new key; tickets of the old one still in flight stay valid until they
/// expire).
#[derive(Debug, Default, Clone)]
pub struct TicketKeys {
    keys: VecDeque<(Vec<u8>, Vec<u8>)>,
}

impl TicketKeys {
    /// Keys remembered.
    pub const KEEP: usize = 4;

    /// Learns `public` (32 bytes), forgetting the oldest beyond [`TicketKeys::KEEP`]; false
    /// if it is not an Ed25519 public key.
    pub fn learn(&mut self, public: &[u8]) -> bool {
        if public.len() != 32 {
            return false;
        }
        let id = key_id(public);
        if self.keys.iter().any(|(k, _)| *k == id) {
            return true;
        }
        self.keys.push_back((id, public.to_vec()));
        while self.keys.len() > Self::KEEP {
            self.keys.pop_front();
        }
        true
    }

    /// True once any key is known.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The claims of `t` if its signature verifies under a known key (nothing else checked).
    pub fn verify(&self, t: &v1::Ticket) -> Result<v1::TicketClaims, TicketError> {
        let claims = v1::TicketClaims::decode(t.claims.as_slice())
            .map_err(|e| TicketError::Malformed(e.to_string()))?;
        let (_, public) = self
            .keys
            .iter()
            .find(|(id, _)| *id == claims.key_id)
            .ok_or(TicketError::UnknownKey)?;
        UnparsedPublicKey::new(&ED25519, public)
            .verify(&t.claims, &t.signature)
            .map_err(|_| TicketError::BadSignature)?;
        Ok(claims)
    }
}

/// What a learner expects of a ticket.
#[derive(Debug, Clone, Copy)]
pub struct Expect<'a> {
    /// Episode id of the chunks.
    pub episode_id: &'a str,
    /// The learner's own fleet.
    pub fleet: &'a str,
    /// The learner's current registration generation.
    pub generation: u64,
    /// The pushing actor's certificate identity; it must own the ticket's actor session
    /// ([`crate::identity::Identity::owns_session`]).
    pub actor: &'a crate::identity::Identity,
    /// Now, Unix ms.
    pub now_ms: u64,
}

/// Verifies `t` and checks its claims against `e`; the claims on success.
pub fn check(
    keys: &TicketKeys,
    t: Option<&v1::Ticket>,
    e: Expect<'_>,
) -> Result<v1::TicketClaims, TicketError> {
    let c = keys.verify(t.ok_or(TicketError::Missing)?)?;
    if c.episode_id != e.episode_id {
        return Err(TicketError::Mismatch(format!("episode {}", c.episode_id)));
    }
    if c.fleet != e.fleet {
        return Err(TicketError::Mismatch(format!("fleet `{}`", c.fleet)));
    }
    if !e.actor.owns_session(&c.actor_id) {
        return Err(TicketError::Mismatch(format!("actor `{}`", c.actor_id)));
    }
    if c.learner_generation != e.generation {
        return Err(TicketError::Mismatch(format!(
            "learner generation {} (this learner is generation {})",
            c.learner_generation, e.generation
        )));
    }
    if e.now_ms > c.expires_unix_ms {
        return Err(TicketError::Expired(e.now_ms - c.expires_unix_ms));
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identity::Identity;

    fn claims() -> v1::TicketClaims {
        v1::TicketClaims {
            episode_id: "e-1".into(),
            fleet: "A".into(),
            learner_generation: 3,
            seed: 9,
            actor_id: "a1".into(),
            expires_unix_ms: 10_000,
            key_id: vec![],
            max_steps: 360,
            max_rows: 10,
            max_speed_change: 0.114,
            command_delay_steps: 0,
        }
    }

    fn expect(actor: &Identity) -> Expect<'_> {
        Expect {
            episode_id: "e-1",
            fleet: "A",
            generation: 3,
            actor,
            now_ms: 5_000,
        }
    }

    #[test]
    fn a_signed_ticket_for_this_episode_fleet_generation_and_actor_is_accepted() {
        let s = TicketSigner::generate().unwrap();
        let mut k = TicketKeys::default();
        assert!(k.learn(&s.public_key()));
        let c = check(&k, Some(&s.sign(claims())), expect(&Identity::actor("a1"))).unwrap();
        assert_eq!(c.seed, 9);
    }

    #[test]
    fn a_ticket_for_an_instance_session_is_accepted_from_its_certificate_only() {
        let s = TicketSigner::generate().unwrap();
        let mut k = TicketKeys::default();
        k.learn(&s.public_key());
        let t = s.sign(v1::TicketClaims {
            actor_id: "pool/pod-7".into(),
            ..claims()
        });
        assert!(check(&k, Some(&t), expect(&Identity::actor("pool"))).is_ok());
        assert!(matches!(
            check(&k, Some(&t), expect(&Identity::actor("pod-7"))),
            Err(TicketError::Mismatch(_))
        ));
    }

    #[test]
    fn tickets_that_are_missing_forged_foreign_or_expired_are_refused() {
        let a1 = Identity::actor("a1");
        let a2 = Identity::actor("a2");
        let s = TicketSigner::generate().unwrap();
        let other = TicketSigner::generate().unwrap();
        let mut k = TicketKeys::default();
        k.learn(&s.public_key());
        let t = s.sign(claims());
        assert_eq!(check(&k, None, expect(&a1)), Err(TicketError::Missing));
        assert_eq!(
            check(&k, Some(&other.sign(claims())), expect(&a1)),
            Err(TicketError::UnknownKey)
        );
        let mut tampered = t.clone();
        let mut c = claims();
        c.actor_id = "rogue".into();
        c.key_id = k.keys[0].0.clone();
        tampered.claims = c.encode_to_vec();
        assert_eq!(
            check(&k, Some(&tampered), expect(&a1)),
            Err(TicketError::BadSignature)
        );
        for (e, what) in [
            (
                Expect {
                    episode_id: "e-2",
                    ..expect(&a1)
                },
                "episode",
            ),
            (
                Expect {
                    fleet: "B",
                    ..expect(&a1)
                },
                "fleet",
            ),
            (
                Expect {
                    actor: &a2,
                    ..expect(&a1)
                },
                "actor",
            ),
            (
                Expect {
                    generation: 4,
                    ..expect(&a1)
                },
                "generation",
            ),
        ] {
            match check(&k, Some(&t), e) {
                Err(TicketError::Mismatch(m)) => assert!(m.contains(what), "{m}"),
                r => panic!("{what}: {r:?}"),
            }
        }
        assert_eq!(
            check(
                &k,
                Some(&t),
                Expect {
                    now_ms: 10_500,
                    ..expect(&a1)
                }
            ),
            Err(TicketError::Expired(500))
        );
    }

    #[test]
    fn a_learner_keeps_exactly_the_last_four_coordinator_keys() {
        let mut k = TicketKeys::default();
        let signers: Vec<TicketSigner> =
            (0..6).map(|_| TicketSigner::generate().unwrap()).collect();
        for s in &signers {
            k.learn(&s.public_key());
        }
        assert!(!k.learn(&[0u8; 5]));
        // Relearning a kept key neither duplicates it nor evicts another.
        assert!(k.learn(&signers[3].public_key()));
        let accepted: Vec<bool> = signers
            .iter()
            .map(|s| check(&k, Some(&s.sign(claims())), expect(&Identity::actor("a1"))).is_ok())
            .collect();
        assert_eq!(accepted, [false, false, true, true, true, true]);
        assert_eq!(
            check(
                &k,
                Some(&signers[1].sign(claims())),
                expect(&Identity::actor("a1"))
            ),
            Err(TicketError::UnknownKey)
        );
    }
}
