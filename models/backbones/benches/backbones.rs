//! Encode latency of the backbones on this machine's CPU.
//!
//!     cargo bench -p fiveshot-backbones            # full measurement, a table on stdout
//!     cargo bench -p fiveshot-backbones -- --scratch-only   # the scratch CNN's training step
//!
//! Under `cargo test --all-targets` (no `--bench` argument) each case runs once, as a smoke
//! test. The EfficientNet and MiniLM cases need the weights from `.ci/setup`.

#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use fiveshot_backbones::depthwise::DepthwiseConv;
use fiveshot_backbones::weights::Weights;
use fiveshot_backbones::{
    DefaultWeights, EfficientNetLite0, EfficientNetTap, Fit, RgbFrame, ScratchCnn,
    ScratchCnnConfig, TextEncoder, VisionBackbone, frames_to_tensor,
};

struct Bench {
    full: bool,
}

impl Bench {
    /// Median and 90th percentile of `f` in ms.
    fn time(&self, label: &str, mut f: impl FnMut()) -> f64 {
        let (warmup, budget, min_iters) = if self.full {
            (3, Duration::from_secs(3), 15)
        } else {
            (0, Duration::ZERO, 1)
        };
        for _ in 0..warmup {
            f();
        }
        let mut samples = Vec::new();
        let start = Instant::now();
        while samples.len() < min_iters || start.elapsed() < budget {
            let t = Instant::now();
            f();
            samples.push(t.elapsed().as_secs_f64() * 1e3);
        }
        samples.sort_by(f64::total_cmp);
        let median = samples[samples.len() / 2];
        let p90 = samples[(samples.len() * 9 / 10).min(samples.len() - 1)];
        println!(
            "| {label} | {median:.2} | {p90:.2} | {:.0} | {} |",
            1e3 / median,
            samples.len()
        );
        median
    }
}

/// The 16 blocks of EfficientNet-Lite0 at `input` px: (depthwise channels, kernel, stride,
/// input side, block input channels, block output channels).
fn depthwise_layers(input: usize) -> Vec<(usize, usize, usize, usize, usize, usize)> {
    let stages = [
        (1, 3, 1, 1, 32, 16),
        (2, 3, 2, 6, 16, 24),
        (2, 5, 2, 6, 24, 40),
        (3, 3, 2, 6, 40, 80),
        (3, 5, 1, 6, 80, 112),
        (4, 5, 2, 6, 112, 192),
        (1, 3, 1, 6, 192, 320),
    ];
    let mut side = input / 2;
    let mut out = Vec::new();
    for (repeats, k, stride, expand, cin, cout) in stages {
        for r in 0..repeats {
            let (cin, stride) = if r == 0 { (cin, stride) } else { (cout, 1) };
            out.push((cin * expand, k, stride, side, cin, cout));
            side = side.div_ceil(stride);
        }
    }
    out
}

/// Random stand-in for the policy heads, to size a whole step (not a model).
struct StandInHead {
    proj: Tensor,
    queries: Tensor,
    w1: Tensor,
    w2: Tensor,
}

impl StandInHead {
    fn new(dev: &Device) -> Self {
        let r = |shape: (usize, usize)| Tensor::randn(0f32, 0.02f32, shape, dev).unwrap();
        Self {
            proj: r((1280, 256)),
            queries: r((8, 256)),
            w1: r((8 * 256, 256)),
            w2: r((256, 7)),
        }
    }

    fn forward(&self, tokens: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, c) = tokens.dims3()?;
        let kv = tokens.reshape((b * n, c))?.matmul(&self.proj)?; // both cameras' tokens
        let att = candle_nn::ops::softmax_last_dim(&(self.queries.matmul(&kv.t()?)? / 16.0)?)?;
        let pooled = att.matmul(&kv)?.reshape((1, 8 * 256))?;
        pooled.matmul(&self.w1)?.relu()?.matmul(&self.w2)
    }
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let b = Bench { full };
    let dev = Device::Cpu;
    if std::env::args().any(|a| a == "--scratch-only") {
        scratch_training(full, &dev);
        return;
    }
    println!(
        "fiveshot-backbones encode latency ({} mode, {} rayon threads)\n",
        if full { "bench" } else { "smoke" },
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!("| case | median ms | p90 ms | Hz | runs |\n|---|---|---|---|---|");

    // Depthwise convs: fused NHWC kernel vs candle's grouped conv2d, summed over the network.
    for batch in [1, 2] {
        let layers: Vec<(DepthwiseConv, Tensor)> = depthwise_layers(128)
            .into_iter()
            .map(|(c, k, s, side, _, _)| {
                let w = Tensor::randn(0f32, 1f32, (c, 1, k, k), &dev).unwrap();
                let bias = Tensor::zeros(c, DType::F32, &dev).unwrap();
                let x = Tensor::randn(0f32, 1f32, (batch, side, side, c), &dev).unwrap();
                (DepthwiseConv::new(&w, &bias, s, true).unwrap(), x)
            })
            .collect();
        b.time(
            &format!("16 depthwise convs @128 px, B={batch}, fused NHWC (1 thread, default)"),
            || {
                for (conv, x) in &layers {
                    conv.forward(x).unwrap();
                }
            },
        );
        let two: Vec<DepthwiseConv> = layers
            .iter()
            .map(|(c, _)| c.clone().with_max_threads(2))
            .collect();
        b.time(
            &format!("16 depthwise convs @128 px, B={batch}, fused NHWC, 2 threads"),
            || {
                for (conv, (_, x)) in two.iter().zip(&layers) {
                    conv.forward(x).unwrap();
                }
            },
        );
        b.time(
            &format!("16 depthwise convs @128 px, B={batch}, candle grouped conv2d"),
            || {
                for (conv, x) in &layers {
                    conv.forward_grouped(x).unwrap();
                }
            },
        );
    }

    // The other parts of EfficientNet-Lite0 at 128 px, B=2: the stem conv and the 1x1 convs
    // (matrix products over [B*H*W, C]), to see where a step's time goes.
    {
        let x = Tensor::rand(0f32, 1f32, (2, 3, 129, 129), &dev).unwrap();
        let w = Tensor::randn(0f32, 1f32, (32, 3, 3, 3), &dev).unwrap();
        b.time("stem 3x3/2 conv (candle conv2d) @128 px, B=2", || {
            x.conv2d(&w, 0, 2, 1, 1).unwrap();
        });
        let mut mats = Vec::new();
        let pair = |m: usize, k: usize, n: usize| {
            (
                Tensor::rand(0f32, 1f32, (m, k), &dev).unwrap(),
                Tensor::randn(0f32, 1f32, (k, n), &dev).unwrap(),
            )
        };
        for (mid, _k, s, side, cin, cout) in depthwise_layers(128) {
            if mid != cin {
                mats.push(pair(2 * side * side, cin, mid)); // expand
            }
            let out_side = side.div_ceil(s);
            mats.push(pair(2 * out_side * out_side, mid, cout)); // project
        }
        mats.push(pair(2 * 16, 320, 1280)); // head
        b.time(
            &format!("{} 1x1 convs as matmuls @128 px, B=2", mats.len()),
            || {
                for (a, w) in &mats {
                    a.matmul(w).unwrap();
                }
            },
        );
    }

    match DefaultWeights::find(None) {
        Ok(paths) => {
            let weights = Weights::load(&paths.efficientnet, &dev).unwrap();
            let sizes: &[usize] = if full { &[96, 128, 160, 224] } else { &[128] };
            for &size in sizes {
                let model = EfficientNetLite0::from_weights(&weights, size).unwrap();
                for batch in [1, 2] {
                    let x = Tensor::rand(0f32, 1f32, (batch, 3, size, size), &dev).unwrap();
                    b.time(
                        &format!(
                            "EfficientNet-Lite0 encode {size} px, B={batch} ({} tokens)",
                            model.num_tokens()
                        ),
                        || {
                            model.encode(&x).unwrap();
                        },
                    );
                }
            }
            // The stride-16 tap: stages 6-7 and the head are not run.
            for &size in if full {
                &[96usize, 128][..]
            } else {
                &[128][..]
            } {
                let model = EfficientNetLite0::from_weights(&weights, size)
                    .unwrap()
                    .with_tap(EfficientNetTap::Stride16);
                for batch in [1, 2] {
                    let x = Tensor::rand(0f32, 1f32, (batch, 3, size, size), &dev).unwrap();
                    b.time(
                        &format!(
                            "EfficientNet-Lite0 stride-16 tap {size} px, B={batch} ({} tokens x {})",
                            model.num_tokens(),
                            model.token_dim()
                        ),
                        || {
                            model.encode(&x).unwrap();
                        },
                    );
                }
            }
            // A policy step's vision part: both cameras (B=2) at the default size, then a
            // stand-in for the Stage II heads (projection to 256, 8-query cross-attention over
            // the 32 tokens, MLP to a 7-d action). The real heads live in fiveshot-models.
            let head = StandInHead::new(&dev);
            let frame = vec![127u8; 128 * 128 * 3];
            let cams = [RgbFrame {
                data: &frame,
                width: 128,
                height: 128,
            }; 2];
            for size in [96, 128] {
                let model = EfficientNetLite0::from_weights(&weights, size).unwrap();
                b.time(
                    &format!("policy step stand-in: 2 x 128x128 frames -> {size} px -> encode B=2 -> head"),
                    || {
                        let x = frames_to_tensor(&cams, size, Fit::Stretch, &dev).unwrap();
                        let tokens = model.encode(&x).unwrap();
                        head.forward(&tokens).unwrap();
                    },
                );
            }
            // Frame preparation: two 640x480 RGB u8 frames -> [2, 3, 128, 128].
            let frame = vec![127u8; 640 * 480 * 3];
            let frames = [RgbFrame {
                data: &frame,
                width: 640,
                height: 480,
            }; 2];
            b.time("resize 2 x 640x480 RGB u8 -> 128 px", || {
                frames_to_tensor(&frames, 128, Fit::Stretch, &dev).unwrap();
            });
            let small = vec![127u8; 128 * 128 * 3];
            let small = [RgbFrame {
                data: &small,
                width: 128,
                height: 128,
            }; 2];
            b.time("resize 2 x 128x128 RGB u8 -> 128 px", || {
                frames_to_tensor(&small, 128, Fit::Stretch, &dev).unwrap();
            });
            let minilm = fiveshot_backbones::MiniLm::load(&paths.minilm_dir, &dev).unwrap();
            b.time("MiniLM embed 1 instruction (once per episode)", || {
                minilm
                    .embed(&["pick up the red cube and place it in the bowl"])
                    .unwrap();
            });
        }
        Err(e) => println!("\n(EfficientNet/MiniLM skipped: {e})"),
    }

    scratch_training(full, &dev);

    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let scratch = ScratchCnn::new(vb, ScratchCnnConfig::default()).unwrap();
    let s = scratch.input_size();
    for batch in [1, 2] {
        let x = Tensor::rand(0f32, 1f32, (batch, 3, s, s), &dev).unwrap();
        b.time(
            &format!("ScratchCnn (default cfg) forward {s} px, B={batch}"),
            || {
                scratch.encode(&x).unwrap();
            },
        );
    }
}

/// One training step's forward and backward of the scratch CNN on 128 images (a Stage II batch
/// of 32 samples x 2 history steps x 2 cameras), through the reshape-and-matmul convolutions it
/// trains with and through candle's `conv2d`, alternating, for both configs.
fn scratch_training(full: bool, dev: &Device) {
    let rounds = if full { 5 } else { 1 };
    let images = if full { 128 } else { 2 };
    println!(
        "\nScratch CNN training step (forward + backward, {images} images; median of {rounds} \
         alternating rounds)\n\n| config | patch matmul ms | candle conv2d ms | ratio |\n|---|---|---|---|"
    );
    for (name, cfg) in [
        (
            "adapt (64 px, 8 px patches, 64-128 ch)",
            ScratchCnnConfig::adapt(),
        ),
        (
            "default (96 px, 4 px patches, 32-256 ch)",
            ScratchCnnConfig::default(),
        ),
    ] {
        let varmap = VarMap::new();
        let cnn = ScratchCnn::new(VarBuilder::from_varmap(&varmap, DType::F32, dev), cfg).unwrap();
        let s = cnn.input_size();
        let x = Tensor::rand(0f32, 1f32, (images, 3, s, s), dev).unwrap();
        let step = |tokens: Tensor| {
            let t = Instant::now();
            tokens
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap()
                .backward()
                .unwrap();
            t
        };
        let (mut fast, mut slow) = (Vec::new(), Vec::new());
        for _ in 0..rounds {
            let t = Instant::now();
            step(cnn.encode(&x).unwrap());
            fast.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            step(cnn.encode_candle_conv(&x).unwrap());
            slow.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (f, c) = (median(&mut fast), median(&mut slow));
        println!("| {name} | {f:.0} | {c:.0} | {:.1}x |", c / f);
    }
    println!();
}
