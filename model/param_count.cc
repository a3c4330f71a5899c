#include "model/param_count.h"

#include "model/cair.h"
#include "model/encoders/qwen3_vl/qwen3_vl_encoder.h"

namespace stwam {

namespace {

int64_t Linear(int64_t in, int64_t out, bool bias = true) { return in * out + (bias ? out : 0); }

}  // namespace

int64_t ExpertParameterCount(const ExpertConfig& e, const MoTConfig& mot, bool modulated_head) {
  const int64_t h = e.hidden_dim, a = int64_t{mot.num_heads} * mot.head_dim, f = e.ffn_dim;
  const int64_t patch = int64_t{e.patch_size[0]} * e.patch_size[1] * e.patch_size[2];
  int64_t n = 0;
  n += Linear(mot.text_dim, h) + Linear(h, h);                        // text_embedding
  n += Linear(mot.freq_dim, h) + Linear(h, h);                        // time_embedding
  n += Linear(h, 6 * h);                                              // time_projection
  const int64_t attention = 3 * Linear(h, a) + Linear(a, h) + 2 * a;  // q, k, v, o, norm_q, norm_k
  const int64_t block = 2 * attention + 2 * h /*norm3*/ + Linear(h, f) + Linear(f, h) + 6 * h /*modulation*/;
  n += block * mot.num_layers;
  n += Linear(e.in_dim * patch, h);   // patch embedding / input projection / action encoder
  n += Linear(h, e.out_dim * patch);  // head
  if (modulated_head) n += 2 * h;
  return n;
}

int64_t DinoParameterCount(const DinoConfig& d) {
  const int64_t e = d.embed_dim, m = static_cast<int64_t>(e * d.mlp_ratio), p = d.patch_size;
  int64_t n = Linear(3 * p * p, e) + e /*cls*/ + e /*mask*/ + int64_t{d.num_register_tokens} * e;
  const int64_t layer = 2 * e + Linear(e, e) + Linear(e, e, false) + Linear(e, e) + Linear(e, e) + e + 2 * e +
                        Linear(e, m) + Linear(m, e) + e;
  n += layer * d.num_layers + 2 * e;
  return n;
}

int64_t TextEncoderParameterCount(const TextEncoderConfig& t) {
  const int64_t d = t.dim, a = t.dim_attn, f = t.ffn_dim;
  const int64_t layer = d + 4 * d * a + d + 3 * d * f + int64_t{t.num_buckets} * t.num_heads;
  return int64_t{t.vocab_size} * d + layer * t.num_layers + d;
}

std::vector<ComponentParameters> CountParameters(const ModelConfig& c) {
  std::vector<ComponentParameters> out = {
      {"video expert", ExpertParameterCount(c.mot.video, c.mot, true)},
      {"semantic expert", ExpertParameterCount(c.mot.dino, c.mot, true)},
      {"action expert", ExpertParameterCount(c.mot.action, c.mot, false)},
      {"proprio encoder", Linear(c.state_dim, c.mot.text_dim)},
  };
  if (c.cair.enabled) {
    out.push_back({"CAIR", CairParameterCount(c.cair, c.dino.embed_dim, c.mot.text_dim, c.HistoryFrames())});
  }
  out.push_back({"DINOv3 encoder (frozen)", DinoParameterCount(c.dino), false});
  out.push_back({"umT5 encoder (frozen)", TextEncoderParameterCount(c.text), false});
  if (c.cair.enabled) out.push_back({"Qwen3-VL (frozen)", Qwen3VlParameterCount(c.vlm), false});
  return out;
}

}  // namespace stwam
