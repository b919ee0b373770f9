//! PVNet's network (REFERENCE.md): an ImageNet ResNet18 run at output stride 8 (layer3 and
//! layer4 dilated by 2 and 4 instead of strided), a 512->256 conv, and a decoder that
//! upsamples back to the input with skip connections, ending in 2 segmentation channels and
//! 2 x 9 vector-field channels. Variable names follow PVNet's (`resnet18_8s.*` is torchvision's
//! `resnet18` layout, `conv8s.*` and so on the decoder), so torchvision weights load by name.

use crate::precision::{Autocast, Precision};
use anyhow::{bail, Result};
use tch::nn::{self, ConvConfig, ModuleT};
use tch::{Kind, Tensor};

/// Segmentation channels (background, object) and keypoints.
pub const SEG_CHANNELS: i64 = 2;
pub const KEYPOINTS: i64 = 9;

fn conv(
    p: nn::Path,
    cin: i64,
    cout: i64,
    k: i64,
    stride: i64,
    dilation: i64,
    bias: bool,
) -> nn::Conv2D {
    let cfg = ConvConfig {
        stride,
        padding: dilation * (k / 2),
        dilation,
        bias,
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, k, cfg)
}

fn bn(p: nn::Path, c: i64) -> nn::BatchNorm {
    nn::batch_norm2d(p, c, Default::default())
}

#[derive(Debug)]
struct BasicBlock {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
    downsample: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl BasicBlock {
    fn new(p: nn::Path, cin: i64, cout: i64, stride: i64, dilation: i64) -> BasicBlock {
        let downsample = (stride != 1 || cin != cout).then(|| {
            (
                conv(&p / "downsample" / 0, cin, cout, 1, stride, 1, false),
                bn(&p / "downsample" / 1, cout),
            )
        });
        BasicBlock {
            conv1: conv(&p / "conv1", cin, cout, 3, stride, dilation, false),
            bn1: bn(&p / "bn1", cout),
            conv2: conv(&p / "conv2", cout, cout, 3, 1, dilation, false),
            bn2: bn(&p / "bn2", cout),
            downsample,
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        // ReLUs in place, as torchvision's ResNet (ReLU(inplace=True)).
        let out = x.apply(&self.conv1).apply_t(&self.bn1, train).relu_();
        let out = out.apply(&self.conv2).apply_t(&self.bn2, train);
        let identity = match &self.downsample {
            Some((c, b)) => x.apply(c).apply_t(b, train),
            None => x.shallow_clone(),
        };
        (out + identity).relu_()
    }
}

fn layer(p: nn::Path, cin: i64, cout: i64, stride: i64, dilation: i64) -> Vec<BasicBlock> {
    vec![
        BasicBlock::new(&p / 0, cin, cout, stride, dilation),
        BasicBlock::new(&p / 1, cout, cout, 1, dilation),
    ]
}

/// A 3x3 conv, BN, LeakyReLU(0.1) stage of the decoder.
#[derive(Debug)]
struct Stage {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
}

impl Stage {
    fn new(p: nn::Path, cin: i64, cout: i64) -> Stage {
        Stage {
            conv: conv(&p / 0, cin, cout, 3, 1, 1, false),
            bn: bn(&p / 1, cout),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        // In place, as PVNet's nn.LeakyReLU(0.1, inplace=True): at 640x480 a fresh output is
        // tens of MB of new pages per stage (batch norm's backward needs its input, not this).
        let mut y = x.apply(&self.conv).apply_t(&self.bn, train);
        leaky_relu_(&mut y, 0.1);
        y
    }
}

extern "C" {
    fn dpvl_leaky_relu_(
        x: *mut std::ffi::c_void,
        slope: f64,
        error: *mut std::ffi::c_char,
        error_len: i32,
    ) -> i32;
}

/// PyTorch's `leaky_relu_(x, slope)`: in place, differentiable.
pub fn leaky_relu_(x: &mut Tensor, slope: f64) {
    let mut error = [0u8; 512];
    // SAFETY: `x` is a live tensor that we hold mutably.
    let status = unsafe {
        dpvl_leaky_relu_(
            x.as_mut_ptr() as *mut std::ffi::c_void,
            slope,
            error.as_mut_ptr() as *mut std::ffi::c_char,
            error.len() as i32,
        )
    };
    if status != 0 {
        // leaky_relu_ fails only where any elementwise op would (e.g. an integer tensor).
        panic!("leaky_relu_: {}", crate::precision::shim_error(&error));
    }
}

/// The network's outputs, at the input's resolution.
pub struct Output {
    /// Logits, `[B, 2, H, W]`.
    pub segmentation: Tensor,
    /// `[B, 18, H, W]`: (x, y) per keypoint.
    pub vectors: Tensor,
    /// The amodal head's logits, `[B, 2, H, W]`: the object's whole silhouette, hidden parts
    /// included; for a network built with one.
    pub amodal: Option<Tensor>,
}

#[derive(Debug)]
pub struct PvNet {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    layers: [Vec<BasicBlock>; 4],
    fc: Stage,
    conv8s: Stage,
    conv4s: Stage,
    conv2s: Stage,
    convraw: Stage,
    head: nn::Conv2D,
    /// A second 1x1 head on the same features: background or object for every pixel the
    /// object covers, seen or hidden. Occlusion is where the pose is lost (the paper's
    /// Sec. 4.3), and the silhouette fit that corrects PnP's distance needs the whole outline
    /// to judge by; the visible mask shows only part of it.
    amodal: Option<nn::Conv2D>,
    mean: Tensor,
    std: Tensor,
    /// What the convolutions compute in; the outputs are fp32 either way.
    pub precision: Precision,
    /// Whether images enter in channels-last (NHWC) memory layout, which oneDNN runs faster on
    /// the CPU; the weights are converted by [`crate::train::Model::set_precision`].
    pub channels_last: bool,
}

/// Runs `f`, turning libtorch's out-of-memory failure (which tch raises as a panic) into an
/// error that says what to do. Other panics are bugs and go on unwinding.
pub fn guard_memory<T>(what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("");
            if is_out_of_memory(msg) {
                // libtorch's message carries a C++ backtrace: keep the size it asked for.
                let asked = msg
                    .split("you tried to allocate ")
                    .nth(1)
                    .and_then(|r| r.split(' ').next())
                    .and_then(|n| n.parse::<f64>().ok())
                    .map(|b| format!(" (one allocation of {:.0} MB failed)", b / 1e6))
                    .unwrap_or_default();
                bail!(
                    "{what} ran out of memory{asked}: use a smaller image, --size or --batch, or --device cuda"
                );
            }
            std::panic::resume_unwind(payload)
        }
    }
}

/// Whether a libtorch error message is an allocation failure.
pub fn is_out_of_memory(msg: &str) -> bool {
    [
        "DefaultCPUAllocator",
        "out of memory",
        "Out of memory",
        "can't allocate",
        "bad_alloc",
    ]
    .iter()
    .any(|k| msg.contains(k))
}

/// The same `[N, C, H, W]` tensor stored channels-last (NHWC strides), as PyTorch's
/// `contiguous(memory_format=torch.channels_last)`. Other ranks are returned as they are.
pub fn to_channels_last(t: &Tensor) -> Tensor {
    if t.dim() != 4 {
        return t.shallow_clone();
    }
    t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// Whether a 4-D tensor is stored channels-last (its channel stride is 1, and it is dense).
pub fn is_channels_last(t: &Tensor) -> bool {
    let (size, stride) = (t.size(), t.stride());
    size.len() == 4
        && stride[1] == 1
        && stride[3] == size[1]
        && stride[2] == size[1] * size[3]
        && stride[0] == size[1] * size[2] * size[3]
}

impl PvNet {
    pub fn new(root: &nn::Path) -> PvNet {
        PvNet::with_amodal(root, false)
    }

    /// The network, with the amodal head (variables `amodal.*`) when `amodal`.
    pub fn with_amodal(root: &nn::Path, amodal: bool) -> PvNet {
        let r = root / "resnet18_8s";
        let fc = r.clone() / "fc";
        PvNet {
            conv1: conv(&r / "conv1", 3, 64, 7, 2, 1, false),
            bn1: bn(&r / "bn1", 64),
            layers: [
                layer(&r / "layer1", 64, 64, 1, 1),
                layer(&r / "layer2", 64, 128, 2, 1),
                // Output stride 8: the strides of layer3 and layer4 become dilations.
                layer(&r / "layer3", 128, 256, 1, 2),
                layer(&r / "layer4", 256, 512, 1, 4),
            ],
            // PVNet's fc is conv3x3 + BN + ReLU; a Stage's LeakyReLU is replaced below.
            fc: Stage {
                conv: conv(&fc / 0, 512, 256, 3, 1, 1, false),
                bn: bn(&fc / 1, 256),
            },
            conv8s: Stage::new(root / "conv8s", 256 + 128, 128),
            conv4s: Stage::new(root / "conv4s", 128 + 64, 64),
            conv2s: Stage::new(root / "conv2s", 64 + 64, 32),
            convraw: Stage::new(root / "convraw", 32 + 3, 32),
            head: nn::conv2d(
                root / "convraw" / 3,
                32,
                SEG_CHANNELS + 2 * KEYPOINTS,
                1,
                ConvConfig {
                    bias: true,
                    ..Default::default()
                },
            ),
            amodal: amodal.then(|| {
                nn::conv2d(
                    root / "amodal",
                    32,
                    SEG_CHANNELS,
                    1,
                    ConvConfig {
                        bias: true,
                        ..Default::default()
                    },
                )
            }),
            mean: Tensor::from_slice(&[0.485f32, 0.456, 0.406])
                .view([1, 3, 1, 1])
                .to_device(root.device()),
            std: Tensor::from_slice(&[0.229f32, 0.224, 0.225])
                .view([1, 3, 1, 1])
                .to_device(root.device()),
            precision: Precision::Fp32,
            channels_last: false,
        }
    }

    /// The weight of the last layer both outputs share (the decoder's final 3x3 conv, before
    /// the 1x1 head that splits into segmentation and vectors): where GradNorm measures the
    /// tasks' gradient norms.
    pub fn last_shared_weight(&self) -> &Tensor {
        &self.convraw.conv.ws
    }

    /// Whether the network has the amodal head.
    pub fn has_amodal(&self) -> bool {
        self.amodal.is_some()
    }

    /// `image`: `[B, 3, H, W]` RGB in [0, 1], H and W multiples of 8. Running out of memory
    /// (a huge image or batch) is an error, not a panic.
    pub fn forward_t(&self, image: &Tensor, train: bool) -> Result<Output> {
        guard_memory("the network's forward pass", || {
            self.forward_unguarded(image, train)
        })
    }

    fn forward_unguarded(&self, image: &Tensor, train: bool) -> Result<Output> {
        let size = image.size();
        if size.len() != 4
            || size[1] != 3
            || size[2] % 8 != 0
            || size[3] % 8 != 0
            || size[2] < 8
            || size[3] < 8
        {
            bail!(
                "the network takes [B, 3, H, W] images with H and W multiples of 8, got {size:?}"
            );
        }
        // PyTorch's autocast policy: convolutions in bf16, everything that is not a
        // convolution or a matrix product as its inputs are; the outputs go back to fp32
        // below, so that the losses, softmax and argmax are computed in fp32.
        let autocast = (self.precision == Precision::Bf16).then(|| Autocast::bf16(image.device()));
        let image = if self.channels_last {
            to_channels_last(image)
        } else {
            image.shallow_clone()
        };
        let x = (image.to_kind(self.mean.kind()) - &self.mean) / &self.std;
        let x2s = x.apply(&self.conv1).apply_t(&self.bn1, train).relu_();
        let mut f = x2s.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        let mut skips = Vec::with_capacity(4);
        for l in &self.layers {
            for b in l {
                f = b.forward_t(&f, train);
            }
            skips.push(f.shallow_clone());
        }
        let (x4s, x8s) = (&skips[0], &skips[1]);
        let fc = f.apply(&self.fc.conv).apply_t(&self.fc.bn, train).relu_();
        let up = |t: &Tensor| {
            let s = t.size();
            t.upsample_bilinear2d([s[2] * 2, s[3] * 2], true, None, None)
        };
        let fm = up(&self.conv8s.forward_t(&Tensor::cat(&[&fc, x8s], 1), train));
        let fm = up(&self.conv4s.forward_t(&Tensor::cat(&[&fm, x4s], 1), train));
        let fm = up(&self.conv2s.forward_t(&Tensor::cat(&[&fm, &x2s], 1), train));
        let features = self.convraw.forward_t(&Tensor::cat(&[&fm, &x], 1), train);
        let out = features.apply(&self.head);
        let amodal = self.amodal.as_ref().map(|h| features.apply(h));
        drop(autocast);
        Ok(Output {
            segmentation: out.narrow(1, 0, SEG_CHANNELS).to_kind(Kind::Float),
            vectors: out
                .narrow(1, SEG_CHANNELS, 2 * KEYPOINTS)
                .to_kind(Kind::Float),
            amodal: amodal.map(|a| a.to_kind(Kind::Float)),
        })
    }
}

impl ModuleT for PvNet {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let o = PvNet::forward_t(self, xs, train).expect("valid input");
        Tensor::cat(&[o.segmentation, o.vectors], 1)
    }
}

/// The number of trainable parameters of the architecture, derived from REFERENCE.md layer
/// by layer (weights, BN scales and shifts; BN running statistics are buffers).
pub fn reference_parameter_count() -> i64 {
    let conv = |cin: i64, cout: i64, k: i64| cin * cout * k * k;
    let bn = |c: i64| 2 * c;
    let block = |cin: i64, cout: i64, ds: bool| {
        conv(cin, cout, 3)
            + bn(cout)
            + conv(cout, cout, 3)
            + bn(cout)
            + if ds { conv(cin, cout, 1) + bn(cout) } else { 0 }
    };
    let resnet = conv(3, 64, 7)
        + bn(64)
        + 2 * block(64, 64, false)
        + block(64, 128, true)
        + block(128, 128, false)
        + block(128, 256, true)
        + block(256, 256, false)
        + block(256, 512, true)
        + block(512, 512, false);
    let fc = conv(512, 256, 3) + bn(256);
    let decoder = conv(384, 128, 3)
        + bn(128)
        + conv(192, 64, 3)
        + bn(64)
        + conv(128, 32, 3)
        + bn(32)
        + conv(35, 32, 3)
        + bn(32)
        + (32 * 20 + 20);
    resnet + fc + decoder
}

/// Counts the trainable parameters of a var store.
pub fn parameter_count(vs: &nn::VarStore) -> i64 {
    vs.trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn output_shapes_and_parameter_count_match_the_reference() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = PvNet::new(&vs.root());
        // torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in its fc layer.
        assert_eq!(
            reference_parameter_count(),
            11_689_512 - 513_000 + 1_180_160 + 442_624 + 110_720 + 36_928 + 10_144 + 660
        );
        assert_eq!(parameter_count(&vs), reference_parameter_count());
        tch::no_grad(|| {
            for (h, w) in [(480, 640), (256, 256)] {
                let x = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu));
                let o = net.forward_t(&x, false).unwrap();
                assert_eq!(o.segmentation.size(), vec![1, 2, h, w]);
                assert_eq!(o.vectors.size(), vec![1, 18, h, w]);
            }
        });
        // Sizes that are not multiples of 8 are refused.
        assert!(net
            .forward_t(
                &Tensor::zeros([1, 3, 100, 100], (Kind::Float, Device::Cpu)),
                false
            )
            .is_err());
        assert!(net
            .forward_t(
                &Tensor::zeros([1, 1, 64, 64], (Kind::Float, Device::Cpu)),
                false
            )
            .is_err());
    }

    #[test]
    fn leaky_relu_has_the_slope_and_gradient_asked_for() {
        let x = Tensor::from_slice(&[-2.0f32, -0.5, 0.0, 1.5]).set_requires_grad(true);
        // In place on a non-leaf, as the decoder uses it.
        let mut y = &x * 1.0;
        leaky_relu_(&mut y, 0.1);
        let got = Vec::<f32>::try_from(&y).unwrap();
        assert_eq!(got, vec![-0.2, -0.05, 0.0, 1.5]);
        y.sum(Kind::Float).backward();
        let g = Vec::<f32>::try_from(x.grad()).unwrap();
        assert_eq!(g, vec![0.1, 0.1, 0.1, 1.0]);
    }

    /// Channels-last is a memory layout only: the same weights give the same outputs.
    #[test]
    fn channels_last_computes_the_same_outputs() {
        let mut model = crate::train::Model::new(Device::Cpu, 3);
        let x = Tensor::rand([2, 3, 32, 48], (Kind::Float, Device::Cpu));
        let a = tch::no_grad(|| model.net.forward_t(&x, false)).unwrap();
        model.set_precision(Precision::Fp32, true);
        let w = &model.vs.variables()["resnet18_8s.layer1.0.conv1.weight"];
        assert!(is_channels_last(w), "the weights are stored channels-last");
        let b = tch::no_grad(|| model.net.forward_t(&x, false)).unwrap();
        let diff = (&a.vectors - &b.vectors).abs().max().double_value(&[]);
        let scale = a.vectors.abs().max().double_value(&[]);
        assert!(diff <= 1e-4 * scale.max(1.0), "{diff} of {scale}");
        model.set_precision(Precision::Fp32, false);
        assert!(!is_channels_last(
            &model.vs.variables()["resnet18_8s.layer1.0.conv1.weight"]
        ));
    }

    #[test]
    fn variable_names_follow_torchvision() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _ = PvNet::new(&vs.root());
        let names: std::collections::HashSet<String> = vs.variables().into_keys().collect();
        for n in [
            "resnet18_8s.conv1.weight",
            "resnet18_8s.bn1.running_mean",
            "resnet18_8s.layer3.0.downsample.0.weight",
            "resnet18_8s.layer4.1.bn2.bias",
            "resnet18_8s.fc.0.weight",
            "conv8s.0.weight",
            "convraw.3.bias",
        ] {
            assert!(names.contains(n), "missing {n}");
        }
    }
}
