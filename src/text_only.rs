//! A config field held in text formats only (the TOML of `config.toml`, JSON): a binary format
//! (the checkpoint's and `policy.bin`'s bincode) writes nothing and reads the field's default,
//! so their layout is that of the configs before the field (`latent_live_floor`,
//! `cacla.latent_lr_scale`, `cacla.encoder_delay`; `Trainer::resume` reads them from the run's
//! `config.toml`, by `TrainConfig::take_text_only`, the list to extend with a new field). Use `serialize_with = "crate::text_only::serialize"` and a
//! `deserialize_with` that calls [`deserialize_or`] with the default.
//!
//! Its own module so that `config` and the modules whose config structs it holds
//! (`agent::cacla`) can both use it without importing each other.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

pub fn serialize<S: Serializer, T: Serialize>(v: &T, s: S) -> Result<S::Ok, S::Error> {
    if s.is_human_readable() {
        v.serialize(s)
    } else {
        s.serialize_unit()
    }
}

pub fn deserialize_or<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
    default: T,
) -> Result<T, D::Error> {
    if d.is_human_readable() {
        T::deserialize(d)
    } else {
        <()>::deserialize(d)?;
        Ok(default)
    }
}
