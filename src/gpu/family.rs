//! Kernel families: the variants of one op (matmul, conv2d, ...), which one each adapter runs,
//! and the environment variable that overrides the choice.
//!
//! Every family is an enum declared with `kernel_family!` and one [`Family`] table entry: its
//! variant names, the default on GPUs and on CPU adapters, and the variant (if any) that needs
//! fixed-width subgroups and the widths it takes. The macro writes the enum's `NAMES`, `parse`,
//! `name`, `for_gpu`, `available` (and `ENV` where the family has one) from that entry, so the
//! families cannot drift apart in how they parse, name or fall back.

use super::Gpu;
use crate::error::{Error, Result};
use std::sync::OnceLock;

/// How a kernel family picks its variant on an adapter.
pub struct Family<K: 'static> {
    /// What parse errors name the family as.
    pub op: &'static str,
    /// Environment variable that forces a variant (unset or unparsable: no override).
    pub env: Option<&'static str>,
    /// Every variant by name.
    pub names: &'static [(&'static str, K)],
    /// The default on hardware adapters.
    pub gpu: K,
    /// The default on CPU adapters, unless the subgroup variant can run there.
    pub cpu: K,
    /// The variant that needs fixed-width subgroups, and the widths it takes; where it can run
    /// on a CPU adapter it is that adapter's default.
    pub subgroup: Option<(K, &'static [u32])>,
}

impl<K: Copy + PartialEq + 'static> Family<K> {
    /// The subgroup width the subgroup variant runs with on `gpu`, if it can run there.
    pub fn lanes(&self, gpu: &Gpu) -> Option<u32> {
        let (_, widths) = self.subgroup?;
        gpu.fixed_subgroup_size().filter(|s| widths.contains(s))
    }
    /// Whether `k` can run on `gpu`.
    pub fn available(&self, k: K, gpu: &Gpu) -> bool {
        match self.subgroup {
            Some((s, _)) if s == k => self.lanes(gpu).is_some(),
            _ => true,
        }
    }
    /// The variant `gpu` runs when nothing is forced.
    pub fn default_for(&self, gpu: &Gpu) -> K {
        match self.subgroup {
            _ if !gpu.is_software() => self.gpu,
            Some((s, _)) if self.lanes(gpu).is_some() => s,
            _ => self.cpu,
        }
    }
    /// The variant the environment variable names, if it is set to one; `forced` caches it for
    /// the process.
    pub fn forced(&self, forced: &'static OnceLock<Option<K>>) -> Option<K> {
        *forced.get_or_init(|| {
            self.env.and_then(|var| std::env::var(var).ok()).and_then(|v| self.parse(&v).ok())
        })
    }
    /// The variant for `gpu`: the environment override where it can run, else the default.
    /// `forced` caches the override for the process.
    pub fn for_gpu(&self, gpu: &Gpu, forced: &'static OnceLock<Option<K>>) -> K {
        match self.forced(forced) {
            Some(k) if self.available(k, gpu) => k,
            _ => self.default_for(gpu),
        }
    }
    pub fn parse(&self, s: &str) -> Result<K> {
        parse_variant(self.op, s, self.names)
    }
    pub fn name(&self, k: K) -> &'static str {
        variant_name(k, self.names)
    }
}

/// The variant of a kernel family named `s` (case and surrounding space ignored) in `table`,
/// the family's one list of (name, variant); the error names them all.
pub(crate) fn parse_variant<K: Copy>(op: &'static str, s: &str, table: &[(&'static str, K)]) -> Result<K> {
    let wanted = s.trim().to_ascii_lowercase();
    table.iter().find(|(name, _)| *name == wanted).map(|&(_, k)| k).ok_or_else(|| {
        let names: Vec<&str> = table.iter().map(|(name, _)| *name).collect();
        let expected = match names.split_last() {
            Some((last, [])) => last.to_string(),
            Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
            None => String::new(),
        };
        Error::invalid(op, format!("unknown kernel '{wanted}': expected {expected}"))
    })
}

/// The name of `k` in its family's `table`.
pub(crate) fn variant_name<K: Copy + PartialEq>(k: K, table: &[(&'static str, K)]) -> &'static str {
    table.iter().find(|(_, v)| *v == k).map(|(name, _)| *name).unwrap_or("?")
}

/// Declares a kernel family: the enum, its variants with their names, and its [`Family`] entry
/// (`op`, optional `env`, `gpu`, `cpu`, optional `subgroup: Variant on [widths]`).
macro_rules! kernel_family {
    (
        $(#[$meta:meta])*
        pub enum $family:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $name:literal, )+
        }
        op: $op:literal,
        $( env: $env:literal, )?
        gpu: $gpu:ident,
        cpu: $cpu:ident,
        $( subgroup: $sub:ident on [$($lanes:literal),+], )?
    ) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum $family {
            $( $(#[$vmeta])* $variant, )+
        }

        impl $family {
            $(
                /// Environment variable that overrides the per-adapter choice.
                pub const ENV: &'static str = $env;
            )?

            /// Every variant by name.
            pub const NAMES: [(&'static str, Self); [$($name),+].len()] = [$(($name, Self::$variant)),+];

            /// The family's table entry.
            pub(crate) const FAMILY: $crate::gpu::family::Family<Self> = $crate::gpu::family::Family {
                op: $op,
                env: {
                    #[allow(unused_variables)]
                    let env: Option<&'static str> = None;
                    $( let env = Some($env); )?
                    env
                },
                names: &Self::NAMES,
                gpu: Self::$gpu,
                cpu: Self::$cpu,
                subgroup: {
                    #[allow(unused_variables)]
                    let subgroup: Option<(Self, &'static [u32])> = None;
                    $(
                        let widths: &'static [u32] = &[$($lanes),+];
                        let subgroup = Some((Self::$sub, widths));
                    )?
                    subgroup
                },
            };

            pub fn parse(s: &str) -> $crate::error::Result<Self> {
                Self::FAMILY.parse(s)
            }
            /// The process's cache of the environment override.
            fn forced_cell() -> &'static std::sync::OnceLock<Option<$family>> {
                static FORCED: std::sync::OnceLock<Option<$family>> = std::sync::OnceLock::new();
                &FORCED
            }
            /// The variant the environment override names, if it names one (whether or not it can
            /// run here): what a choice of its own by shape must leave alone.
            pub fn forced() -> Option<Self> {
                Self::FAMILY.forced(Self::forced_cell())
            }
            /// The variant for this adapter (the environment override first, where it can run).
            pub fn for_gpu(gpu: &$crate::gpu::Gpu) -> Self {
                Self::FAMILY.for_gpu(gpu, Self::forced_cell())
            }
            /// Whether this variant can run on `gpu`.
            pub fn available(self, gpu: &$crate::gpu::Gpu) -> bool {
                Self::FAMILY.available(self, gpu)
            }
            pub fn name(self) -> &'static str {
                Self::FAMILY.name(self)
            }
        }
    };
}
pub(crate) use kernel_family;
