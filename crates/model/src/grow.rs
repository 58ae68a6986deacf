//! Function-preserving growth of a trained policy (Net2Net's wider networks, with zero
//! weights where a new unit would reach an old one): more channels in the FiLM stage, wider
//! hidden layers in the velocity head.
//!
//! The grown policy computes exactly what the old one did: every old unit keeps its weights,
//! and the weights from a new unit into an old one are zero, so the new units are read by no
//! old unit until training moves those weights. The new units themselves take the random
//! weights of a fresh network of the grown shape, so they carry signal from the first step
//! and the zero weights out of them get gradients.

use burn::module::Param;
use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor, TensorData};

use crate::config::LelanConfig;
use crate::policy::LelanPolicy;
use crate::vision::{GroupNorm, group_norm_groups};

/// How much wider a policy becomes; `None` keeps that part as it is.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Growth {
    /// Channels of the FiLM stem and residual blocks (at least the policy's, the same
    /// channels per norm group: multiples of 16 from 16 on).
    pub film_channels: Option<usize>,
    /// Hidden widths of the velocity head (as many layers as the policy's, each at least as
    /// wide).
    pub head_hidden: Option<Vec<usize>>,
}

impl Growth {
    /// Whether this growth changes nothing.
    pub fn is_none(&self) -> bool {
        self.film_channels.is_none() && self.head_hidden.is_none()
    }

    /// The config of `config` grown, or what about the growth it cannot take.
    pub fn grown_config(&self, config: &LelanConfig) -> Result<LelanConfig, String> {
        let mut grown = config.clone();
        if let Some(c) = self.film_channels {
            let old = config.film.channels;
            if c < old {
                return Err(format!(
                    "film_channels {c} is narrower than the policy's {old} channels"
                ));
            }
            if c / group_norm_groups(c) != old / group_norm_groups(old)
                || !c.is_multiple_of(group_norm_groups(c))
            {
                return Err(format!(
                    "film_channels {c}: its norm groups would hold {} channels each, the \
                     policy's {old} channels hold {} (use a multiple of {} from {old})",
                    c as f64 / group_norm_groups(c) as f64,
                    old / group_norm_groups(old),
                    old / group_norm_groups(old),
                ));
            }
            if config.grounding.is_some() {
                return Err(
                    "film_channels: the policy has a grounding head, which reads the FiLM map"
                        .into(),
                );
            }
            grown.film.channels = c;
        }
        if let Some(hidden) = &self.head_hidden {
            if hidden.len() != config.head_hidden.len() {
                return Err(format!(
                    "head_hidden {hidden:?} has {} layers, the policy's head {:?} has {}",
                    hidden.len(),
                    config.head_hidden,
                    config.head_hidden.len()
                ));
            }
            if let Some((h, o)) = hidden.iter().zip(&config.head_hidden).find(|(h, o)| h < o) {
                return Err(format!(
                    "head_hidden {hidden:?}: {h} is narrower than the policy's layer of {o}"
                ));
            }
            if config.path_modes.is_some_and(|k| k > 1) {
                return Err("head_hidden: the policy's head proposes several paths".into());
            }
            grown.head_hidden = hidden.clone();
        }
        grown.validate()?;
        Ok(grown)
    }
}

/// `policy` (built from `config`) grown by `growth`, with its config: a fresh network of the
/// grown shape (its random weights drawn on `device`) into which every old weight is copied,
/// the weights from new units into old ones zero. Parts the growth does not widen are the
/// old policy's own modules.
pub fn grow(
    policy: LelanPolicy,
    config: &LelanConfig,
    growth: &Growth,
    device: &Device,
) -> Result<(LelanPolicy, LelanConfig), String> {
    let grown_config = growth.grown_config(config)?;
    if growth.is_none() {
        return Ok((policy, grown_config));
    }
    let mut fresh = grown_config.init(device);
    let LelanPolicy {
        film,
        film_projection,
        history,
        layers,
        head,
        grounding,
        ..
    } = policy;
    if let Some(c_new) = growth.film_channels {
        let c = config.film.channels;
        let keep: Vec<usize> = (0..c).collect();
        // conv1 reads [features, coord_x, coord_y]: the coordinates move to the end.
        let with_coords: Vec<usize> = (0..c).chain([c_new, c_new + 1]).collect();
        let rgb = [0, 1, 2];
        for (i, (new, old)) in fresh.film.stem.iter_mut().zip(film.stem).enumerate() {
            let inputs: &[usize] = if i == 0 { &rgb } else { &keep };
            graft_conv(&mut new.conv, &old.conv, &keep, inputs);
            graft_norm(&mut new.norm, &old.norm, &keep);
        }
        for (new, old) in fresh.film.residual.iter_mut().zip(film.residual) {
            graft_conv(&mut new.conv1, &old.conv1, &keep, &with_coords);
            graft_conv(&mut new.conv2, &old.conv2, &keep, &keep);
            graft_norm(&mut new.norm2, &old.norm2, &keep);
        }
        // The generator's outputs are [block, scale | shift, channel].
        let blocks = config.film.num_residual_blocks;
        let film_outputs: Vec<usize> = (0..blocks * 2)
            .flat_map(|pair| (0..c).map(move |ch| pair * c_new + ch))
            .collect();
        let text: Vec<usize> = (0..config.text_dim).collect();
        graft_linear(
            &mut fresh.film.generator,
            &film.generator,
            &text,
            &film_outputs,
        );
        let mut deep = film.deep.into_iter();
        if let (Some(new), Some(old)) = (fresh.film.deep.first_mut(), deep.next()) {
            let outputs: Vec<usize> = (0..old.conv.weight.val().dims()[0]).collect();
            graft_conv(&mut new.conv, &old.conv, &outputs, &keep);
            new.norm = old.norm;
        }
        for (new, old) in fresh.film.deep.iter_mut().skip(1).zip(deep) {
            *new = old;
        }
    } else {
        fresh.film = film;
    }
    if growth.head_hidden.is_some() {
        for (new, old) in fresh.head.layers.iter_mut().zip(&head.layers) {
            let [d_in, d_out] = old.weight.val().dims();
            let inputs: Vec<usize> = (0..d_in).collect();
            let outputs: Vec<usize> = (0..d_out).collect();
            graft_linear(new, old, &inputs, &outputs);
        }
    } else {
        fresh.head = head;
    }
    fresh.film_projection = film_projection;
    fresh.history = history;
    fresh.layers = layers;
    fresh.grounding = grounding;
    Ok((fresh, grown_config))
}

/// `old` (`[out, in, kh, kw]`) copied into `new` at output rows `outputs[o]` and input
/// columns `inputs[i]`; the weights from the other (new) inputs into those rows zeroed.
fn graft_conv(new: &mut Conv2d, old: &Conv2d, outputs: &[usize], inputs: &[usize]) {
    new.weight = graft(&new.weight, &old.weight, [0, 1], outputs, inputs);
    if let (Some(nb), Some(ob)) = (new.bias.as_mut(), old.bias.as_ref()) {
        *nb = graft(nb, ob, [0, 0], outputs, &[]);
    }
}

/// `old` (burn's `[in, out]` weight) copied into `new` at `inputs` × `outputs`, the weights
/// from the other (new) inputs into those outputs zeroed.
fn graft_linear(new: &mut Linear, old: &Linear, inputs: &[usize], outputs: &[usize]) {
    new.weight = graft(&new.weight, &old.weight, [1, 0], outputs, inputs);
    if let (Some(nb), Some(ob)) = (new.bias.as_mut(), old.bias.as_ref()) {
        *nb = graft(nb, ob, [0, 0], outputs, &[]);
    }
}

fn graft_norm(new: &mut GroupNorm, old: &GroupNorm, channels: &[usize]) {
    new.gamma = graft(&new.gamma, &old.gamma, [0, 0], channels, &[]);
    new.beta = graft(&new.beta, &old.beta, [0, 0], channels, &[]);
}

/// A copy of `new` with `old` written into it: along axis `axes[0]` old index `o` goes to
/// `outputs[o]`, along axis `axes[1]` (for tensors of rank 2 or more) old index `i` to
/// `inputs[i]`, other axes as they are. Where the output index is an old one and the input
/// index is not (a new unit into an old one), the value is zero.
fn graft<const D: usize>(
    new: &Param<Tensor<D>>,
    old: &Param<Tensor<D>>,
    axes: [usize; 2],
    outputs: &[usize],
    inputs: &[usize],
) -> Param<Tensor<D>> {
    let fresh = new.val();
    let device = fresh.device();
    let new_shape = fresh.dims();
    let mut values = fresh
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 weights");
    let old_tensor = old.val();
    let old_shape = old_tensor.dims();
    let old_values = old_tensor
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 weights");
    let strides = |shape: &[usize; D]| {
        let mut s = [1usize; D];
        for d in (0..D.saturating_sub(1)).rev() {
            s[d] = s[d + 1] * shape[d + 1];
        }
        s
    };
    let (new_strides, old_strides) = (strides(&new_shape), strides(&old_shape));
    let two_axes = D >= 2 && axes[0] != axes[1];
    // New units into old ones: zero.
    if two_axes {
        let marks = |len: usize, old: &[usize]| {
            let mut v = vec![false; len];
            for &i in old {
                v[i] = true;
            }
            v
        };
        let is_old_output = marks(new_shape[axes[0]], outputs);
        let is_old_input = marks(new_shape[axes[1]], inputs);
        for (flat, value) in values.iter_mut().enumerate() {
            let o = flat / new_strides[axes[0]] % new_shape[axes[0]];
            let i = flat / new_strides[axes[1]] % new_shape[axes[1]];
            if is_old_output[o] && !is_old_input[i] {
                *value = 0.0;
            }
        }
    }
    for (flat_old, value) in old_values.iter().enumerate() {
        let mut flat_new = 0;
        for d in 0..D {
            let index = flat_old / old_strides[d] % old_shape[d];
            let mapped = if d == axes[0] {
                outputs[index]
            } else if two_axes && d == axes[1] {
                inputs[index]
            } else {
                index
            };
            flat_new += mapped * new_strides[d];
        }
        values[flat_new] = *value;
    }
    Param::from_tensor(Tensor::from_data(
        TensorData::new(values, new_shape),
        &device,
    ))
}
