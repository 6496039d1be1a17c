!!python/object:egoallo.network.EgoDenoiserConfig
activation: gelu
cond_param: ours
d_feedforward: 1024
d_latent: 256
d_noise_emb: 512
decoder_layers: 3
dropout_p: 0.0
encoder_layers: 3
fourier_enc_freqs: 3
include_canonicalized_cpf_rotation_in_cond: true
include_hand_positions_cond: false
include_hands: true
max_t: 1000
noise_conditioning: token
num_heads: 4
positional_encoding: rope
xattn_mode: kv_from_cond_q_from_x
