//! Adapter choice: a hardware GPU when there is one, the software adapter (lavapipe) otherwise.

use crate::error::{Error, Result};
use std::fmt;

/// Packages that provide the software adapter on Debian and Ubuntu.
pub const SOFTWARE_ADAPTER_PACKAGES: &str = "mesa-vulkan-drivers libvulkan1";

/// Which adapter the engine should run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum AdapterChoice {
    /// A hardware GPU if one is present, else the software adapter.
    #[default]
    Auto,
    /// A hardware GPU or an error.
    Gpu,
    /// The software adapter (wgpu's fallback adapter) even when a GPU is present.
    Software,
    /// The K-th hardware GPU, counted from 0 (`gpu:K`): one adapter per process of a
    /// data-parallel run.
    Nth(usize),
    /// The default of the K-th process on a machine: its GPU `K mod GPUs`, or `auto`'s choice
    /// when there is no GPU.
    Local(usize),
}

impl AdapterChoice {
    /// Name of the environment variable read by [`AdapterChoice::from_env`].
    pub const ENV: &'static str = "DECISIONNCE_ADAPTER";

    /// `auto`, `gpu`, `gpu:K` or `software` (also `cpu`, `fallback`).
    pub fn parse(s: &str) -> Result<Self> {
        let lower = s.trim().to_ascii_lowercase();
        if let Some(k) = lower.strip_prefix("gpu:") {
            return k
                .parse()
                .map(Self::Nth)
                .map_err(|_| Error::invalid("adapter", format!("'{s}': gpu:K needs K a GPU number from 0")));
        }
        match lower.as_str() {
            "auto" | "" => Ok(Self::Auto),
            "gpu" | "hardware" => Ok(Self::Gpu),
            "software" | "cpu" | "fallback" => Ok(Self::Software),
            other => Err(Error::invalid(
                "adapter",
                format!("unknown adapter choice '{other}': expected auto, gpu, gpu:K or software"),
            )),
        }
    }

    /// The choice from `DECISIONNCE_ADAPTER`, `Auto` when it is unset.
    pub fn from_env() -> Result<Self> {
        match std::env::var(Self::ENV) {
            Ok(v) => Self::parse(&v),
            Err(_) => Ok(Self::Auto),
        }
    }
}

impl fmt::Display for AdapterChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Auto => "auto",
            Self::Gpu => "gpu",
            Self::Software => "software",
            Self::Nth(k) => return write!(f, "gpu:{k}"),
            Self::Local(_) => "auto",
        })
    }
}

impl std::str::FromStr for AdapterChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::parse(s)
    }
}

pub(crate) fn is_software(info: &wgpu::AdapterInfo) -> bool {
    info.device_type == wgpu::DeviceType::Cpu
}

/// When `info` is the software adapter reached through GL (Mesa's llvmpipe without its Vulkan
/// driver installed): what that costs and the package that gives the faster Vulkan one.
pub fn gl_software_hint(info: &wgpu::AdapterInfo) -> Option<String> {
    (is_software(info) && info.backend == wgpu::Backend::Gl).then(|| {
        format!(
            "this software adapter runs through GL, which has no subgroups (matmul is about 5x slower \
             than on the Vulkan software adapter); `apt-get install {SOFTWARE_ADAPTER_PACKAGES}` gives \
             the Vulkan one"
        )
    })
}

/// Higher is better: discrete before integrated before virtual; native APIs before GL.
fn rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let kind = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 1,
        wgpu::DeviceType::Cpu => 0,
    };
    let backend = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 2,
        wgpu::Backend::Gl => 1,
        _ => 0,
    };
    (kind, backend)
}

/// One line describing an adapter, as `decisionnce info` prints it.
pub fn describe(info: &wgpu::AdapterInfo) -> String {
    let driver = if info.driver.is_empty() {
        String::from("-")
    } else if info.driver_info.is_empty() {
        info.driver.clone()
    } else {
        format!("{} ({})", info.driver, info.driver_info)
    };
    format!("{} [{:?}, {:?}, driver {}]", info.name, info.backend, info.device_type, driver)
}

/// Every adapter wgpu can see on this machine.
pub fn enumerate(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
}

/// Picks the adapter for `choice` from `adapters`. Returns the index and, when `Auto` fell back to
/// the software adapter, a note saying so.
pub(crate) fn choose(infos: &[wgpu::AdapterInfo], choice: AdapterChoice) -> Result<(usize, Option<String>)> {
    let found = || {
        if infos.is_empty() {
            String::from("none")
        } else {
            infos.iter().map(describe).collect::<Vec<_>>().join("; ")
        }
    };
    if infos.is_empty() {
        return Err(Error::NoAdapter(format!(
            "wgpu found no adapter at all. On Debian/Ubuntu install the software adapter with \
             `apt-get install {SOFTWARE_ADAPTER_PACKAGES}`, or install your GPU's Vulkan driver"
        )));
    }
    let best = |pred: &dyn Fn(&wgpu::AdapterInfo) -> bool| {
        infos.iter().enumerate().filter(|(_, i)| pred(i)).max_by_key(|(_, i)| rank(i)).map(|(n, _)| n)
    };
    let hardware = best(&|i| !is_software(i));
    let software = best(&is_software);
    // The GPUs on the best GPU's backend, in the order found (one adapter per card).
    let gpus: Vec<usize> = (0..infos.len())
        .filter(|&i| {
            !is_software(&infos[i]) && hardware.is_some_and(|h| infos[h].backend == infos[i].backend)
        })
        .collect();
    match choice {
        AdapterChoice::Nth(k) => gpus.get(k).map(|&n| (n, None)).ok_or_else(|| {
            Error::NoAdapter(format!(
                "--adapter gpu:{k} asks for GPU {k} (counted from 0), but {} GPUs were found; adapters: {}",
                gpus.len(),
                found()
            ))
        }),
        AdapterChoice::Local(k) if !gpus.is_empty() => Ok((gpus[k % gpus.len()], None)),
        AdapterChoice::Local(_) => choose(infos, AdapterChoice::Auto),
        AdapterChoice::Gpu => hardware.map(|n| (n, None)).ok_or_else(|| {
            Error::NoAdapter(format!(
                "--adapter gpu asks for a hardware GPU, but only these adapters were found: {}",
                found()
            ))
        }),
        AdapterChoice::Software => software.map(|n| (n, gl_software_hint(&infos[n]))).ok_or_else(|| {
            Error::NoAdapter(format!(
                "--adapter software asks for the software adapter, which was not found \
                 (install `{SOFTWARE_ADAPTER_PACKAGES}`); adapters found: {}",
                found()
            ))
        }),
        AdapterChoice::Auto => match (hardware, software) {
            (Some(n), _) => Ok((n, None)),
            (None, Some(n)) => {
                let mut note = format!(
                    "no hardware GPU adapter found; falling back to the software adapter {} (slow)",
                    describe(&infos[n])
                );
                if let Some(hint) = gl_software_hint(&infos[n]) {
                    note = format!("{note}; {hint}");
                }
                Ok((n, Some(note)))
            }
            (None, None) => unreachable!("infos is not empty"),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(name: &str, device_type: wgpu::DeviceType, backend: wgpu::Backend) -> wgpu::AdapterInfo {
        wgpu::AdapterInfo {
            name: name.into(),
            vendor: 0,
            device: 0,
            device_type,
            device_pci_bus_id: String::new(),
            driver: String::new(),
            driver_info: String::new(),
            backend,
            subgroup_min_size: 8,
            subgroup_max_size: 8,
            transient_saves_memory: None,
            limit_bucket: None,
        }
    }

    #[test]
    fn parses_choices() {
        assert_eq!(AdapterChoice::parse("AUTO").unwrap(), AdapterChoice::Auto);
        assert_eq!(AdapterChoice::parse("gpu").unwrap(), AdapterChoice::Gpu);
        assert_eq!(AdapterChoice::parse(" software ").unwrap(), AdapterChoice::Software);
        assert_eq!(AdapterChoice::parse("GPU:3").unwrap(), AdapterChoice::Nth(3));
        assert!(AdapterChoice::parse("gpu:x").unwrap_err().to_string().contains("gpu:K"));
        let err = AdapterChoice::parse("tpu").unwrap_err().to_string();
        assert!(err.contains("tpu") && err.contains("auto, gpu, gpu:K or software"), "{err}");
    }

    #[test]
    fn auto_prefers_discrete_native_gpus_and_notes_the_fallback() {
        use wgpu::{Backend::*, DeviceType::*};
        let all = [
            info("lavapipe", Cpu, Vulkan),
            info("igpu-gl", IntegratedGpu, Gl),
            info("dgpu", DiscreteGpu, Vulkan),
            info("igpu", IntegratedGpu, Vulkan),
        ];
        assert_eq!(choose(&all, AdapterChoice::Auto).unwrap(), (2, None));
        assert_eq!(choose(&all, AdapterChoice::Gpu).unwrap().0, 2);
        assert_eq!(choose(&all, AdapterChoice::Software).unwrap().0, 0);
        // gpu:K counts the GPUs on the best one's backend; a rank's default wraps around them.
        assert_eq!(choose(&all, AdapterChoice::Nth(1)).unwrap().0, 3);
        assert_eq!(choose(&all, AdapterChoice::Local(2)).unwrap().0, 2);
        let err = choose(&all, AdapterChoice::Nth(2)).unwrap_err().to_string();
        assert!(err.contains("gpu:2") && err.contains("2 GPUs"), "{err}");
        let soft = [info("llvmpipe-gl", Cpu, Gl), info("lavapipe", Cpu, Vulkan)];
        let (n, note) = choose(&soft, AdapterChoice::Auto).unwrap();
        assert_eq!(n, 1, "Vulkan before GL");
        assert!(note.unwrap().contains("falling back to the software adapter lavapipe"));
        let err = choose(&soft, AdapterChoice::Gpu).unwrap_err().to_string();
        assert!(err.contains("hardware GPU") && err.contains("lavapipe"), "{err}");
        let err = choose(&all[1..], AdapterChoice::Software).unwrap_err().to_string();
        assert!(err.contains(SOFTWARE_ADAPTER_PACKAGES), "{err}");
        // Vulkan's software adapter needs no hint; GL's says what it costs and what to install.
        assert!(!note_of(&soft, AdapterChoice::Auto).contains("through GL"));
        let gl_only = [info("llvmpipe-gl", Cpu, Gl)];
        for choice in [AdapterChoice::Auto, AdapterChoice::Software] {
            let note = note_of(&gl_only, choice);
            assert!(note.contains("through GL") && note.contains(SOFTWARE_ADAPTER_PACKAGES), "{note}");
        }
    }

    fn note_of(infos: &[wgpu::AdapterInfo], choice: AdapterChoice) -> String {
        choose(infos, choice).unwrap().1.unwrap_or_default()
    }

    #[test]
    fn no_adapter_names_the_packages() {
        let err = choose(&[], AdapterChoice::Auto).unwrap_err().to_string();
        assert!(err.contains("mesa-vulkan-drivers libvulkan1"), "{err}");
    }
}
