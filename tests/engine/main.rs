//! Engine tests on whatever adapter `DECISIONNCE_ADAPTER` picks (the software adapter on a machine
//! without a GPU). One binary, one device: pipelines compile once for all tests.

mod attention;
mod autograd;
mod baselines;
mod batchnorm;
mod clip_model;
mod common;
mod concat;
mod conv;
mod conv_moments;
mod device;
mod dtype;
mod elementwise;
mod embedding;
mod gradcache;
mod infonce;
mod layernorm;
mod linear;
mod matmul;
mod optim;
mod pool;
mod profile;
mod reduce_shape;
mod similarity;
mod smoke;
mod softmax;
mod train;
mod train_steps;
