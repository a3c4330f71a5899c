#include "model/rtc.h"

#include <gtest/gtest.h>

#include <cmath>

#include "model/policy.h"
#include "test_util.h"

namespace stwam {
namespace {

TEST(Rtc, PrefixWeightsFollowThePapersSoftMask) {
  // H = 10, d = 2, s = 4: frozen steps 0-1, decay over steps 2-5 with c = 4/5 .. 1/5, zero from H - s = 6.
  auto w = RtcPrefixWeights(10, 2, 4, 10);
  ASSERT_EQ(w.sizes(), (std::vector<int64_t>{10}));
  const double e1 = std::exp(1.0) - 1;
  const double expected[10] = {1,
                               1,
                               0.8 * std::expm1(0.8) / e1,
                               0.6 * std::expm1(0.6) / e1,
                               0.4 * std::expm1(0.4) / e1,
                               0.2 * std::expm1(0.2) / e1,
                               0,
                               0,
                               0,
                               0};
  for (int i = 0; i < 10; ++i) EXPECT_NEAR(w[i].item<double>(), expected[i], 1e-7) << "step " << i;
  // A prefix that stops early leaves the steps it does not cover at 0.
  auto short_prefix = RtcPrefixWeights(10, 2, 4, 4);
  EXPECT_NEAR(short_prefix[3].item<double>(), expected[3], 1e-7);
  EXPECT_EQ(short_prefix[4].item<double>(), 0.0);
  // d = 0: nothing frozen, the decay starts at step 0.
  EXPECT_LT(RtcPrefixWeights(10, 0, 4, 10)[0].item<double>(), 1.0);
}

TEST(Rtc, GuidanceWeightIsClippedAtBeta) {
  EXPECT_DOUBLE_EQ(RtcGuidanceWeight(1.0, 5.0), 5.0);            // Pure noise: unbounded, clipped.
  EXPECT_DOUBLE_EQ(RtcGuidanceWeight(0.5, 5.0), 2.0);            // (0.25 + 0.25) / 0.25.
  EXPECT_NEAR(RtcGuidanceWeight(0.2, 5.0), 0.68 / 0.16, 1e-12);  // (0.64 + 0.04) / (0.8 * 0.2) = 4.25.
  EXPECT_DOUBLE_EQ(RtcGuidanceWeight(0.9, 5.0), 5.0);            // 0.82 / 0.09 = 9.1, clipped.
  EXPECT_DOUBLE_EQ(RtcGuidanceWeight(0.5, 0.0), 0.0);
}

TEST(Rtc, RequestErrorsNameTheFieldAndTheLimit) {
  RtcRequest r{torch::zeros({20, 7}), 4, 8};
  EXPECT_EQ(RtcRequestError(r, 32, 7), "");
  r.delay = 9;
  EXPECT_EQ(RtcRequestError(r, 32, 7), "rtc.delay 9 must be <= rtc.execution_horizon 8");
  r = {torch::zeros({20, 7}), 4, 29};
  EXPECT_EQ(RtcRequestError(r, 32, 7), "rtc.execution_horizon 29 must be <= action_horizon - rtc.delay = 28");
  r = {torch::zeros({20, 7}), -1, 8};
  EXPECT_EQ(RtcRequestError(r, 32, 7), "rtc.delay -1 must be >= 0");
  r = {torch::zeros({20, 6}), 4, 8};
  EXPECT_EQ(RtcRequestError(r, 32, 7), "rtc.prefix must be [prefix_steps, 7]");
  r = {torch::zeros({3, 7}), 4, 8};
  EXPECT_EQ(RtcRequestError(r, 32, 7), "rtc.prefix_steps 3 must be between rtc.delay = 4 and action_horizon = 32");
  r = {torch::full({20, 7}, NAN), 4, 8};
  EXPECT_EQ(RtcRequestError(r, 32, 7), "rtc.prefix has NaN or infinite values");
}

// The tiny preset with random weights, and a "previous chunk" to continue from.
struct RtcRig {
  explicit RtcRig(double beta = 5.0, int training_max_delay = 0) {
    ModelConfig c = PresetConfig("tiny");
    c.rtc.beta = beta;
    c.rtc.training_max_delay = training_max_delay;
    policy = Policy::Random(c, 42);
    text = policy->EncodeInstruction("open the drawer");
    previous = policy->Act({testing::RandomQuery(*policy, text, 100)}).actions[0];
  }
  // The previous chunk's actions from step `executed` on, as the prefix of a query drawn from `seed`.
  PolicyQuery Query(uint64_t seed, int64_t executed, int64_t delay, int64_t execution_horizon) const {
    auto q = testing::RandomQuery(*policy, text, seed);
    q.rtc = RtcRequest{previous.narrow(0, executed, previous.size(0) - executed).clone(), delay, execution_horizon};
    return q;
  }
  std::unique_ptr<Policy> policy;
  std::shared_ptr<const TextContext> text;
  torch::Tensor previous;  // [H, A].
};

TEST(RtcPolicy, FrozenPrefixIsReturnedAndGuidancePullsTowardsIt) {
  RtcRig rig;
  const int64_t d = 4, s = 8, executed = 8;
  auto q = rig.Query(1, executed, d, s);
  auto guided = rig.policy->Act({q}).actions[0];
  auto plain_query = q;
  plain_query.rtc.reset();
  auto plain = rig.policy->Act({plain_query}).actions[0];
  const auto& prefix = q.rtc->prefix;
  EXPECT_TRUE(testing::AllClose(guided.narrow(0, 0, d), prefix.narrow(0, 0, d), 1e-5, 0));
  // Inside the soft-mask region (steps d .. H - s - 1) the guided chunk is closer to the prefix.
  const int64_t end = rig.policy->config().action_horizon - s;
  auto dist = [&](const torch::Tensor& chunk, int64_t from, int64_t to) {
    return (chunk.narrow(0, from, to - from) - prefix.narrow(0, from, to - from)).abs().mean().item<double>();
  };
  EXPECT_LT(dist(guided, d, d + 4), 0.5 * dist(plain, d, d + 4));
  EXPECT_LT(dist(guided, d, end), dist(plain, d, end));
}

TEST(RtcPolicy, BetaZeroIsThePlainSampler) {
  RtcRig rig(/*beta=*/0.0);
  auto q = rig.Query(3, 6, 5, 10);
  auto guided = rig.policy->Act({q}).actions[0];
  auto plain_query = q;
  plain_query.rtc.reset();
  auto plain = rig.policy->Act({plain_query}).actions[0];
  EXPECT_TRUE(torch::equal(guided.narrow(0, 0, 5), q.rtc->prefix.narrow(0, 0, 5)));
  EXPECT_TRUE(testing::AllClose(guided.narrow(0, 5, 27), plain.narrow(0, 5, 27), 1e-6, 1e-6));
}

TEST(RtcPolicy, MixedBatchEqualsOneByOne) {
  RtcRig rig;
  std::vector<PolicyQuery> batch = {testing::RandomQuery(*rig.policy, rig.text, 7), rig.Query(8, 8, 2, 8),
                                    rig.Query(9, 12, 6, 10), rig.Query(10, 0, 0, 16)};
  auto batched = rig.policy->Act(batch).actions;
  for (size_t i = 0; i < batch.size(); ++i) {
    auto single = rig.policy->Act({batch[i]}).actions[0];
    EXPECT_TRUE(testing::AllClose(batched[static_cast<int64_t>(i)], single, 1e-5, 1e-5)) << "query " << i;
  }
}

// Training-time RTC (config rtc.training_max_delay): delays up to the maximum are served by conditioning
// on the clean prefix, without guidance; larger ones fall back to guided RTC.
TEST(RtcPolicyTrained, PrefixConditionsTheChunkWithoutGuidance) {
  RtcRig trained(/*beta=*/5.0, /*training_max_delay=*/8), trained_beta0(/*beta=*/0.0, 8), guided(/*beta=*/5.0);
  auto q = trained.Query(1, 8, 6, 8);
  auto conditioned = trained.policy->Act({q}).actions[0];
  EXPECT_TRUE(testing::AllClose(conditioned.narrow(0, 0, 6), q.rtc->prefix.narrow(0, 0, 6), 1e-5, 0));
  // Guidance plays no part: the same chunk whatever beta is.
  EXPECT_TRUE(testing::AllClose(trained_beta0.policy->Act({q}).actions[0], conditioned, 1e-6, 1e-6));
  // The prefix reaches the rest of the chunk through attention: it differs from the plain sample and
  // from the guided one.
  auto plain_query = q;
  plain_query.rtc.reset();
  auto plain = trained.policy->Act({plain_query}).actions[0];
  auto tail = [](const torch::Tensor& t) { return t.narrow(0, 6, t.size(0) - 6); };
  EXPECT_GT((tail(conditioned) - tail(plain)).abs().max().item<double>(), 1e-4);
  EXPECT_GT((tail(conditioned) - tail(guided.policy->Act({q}).actions[0])).abs().max().item<double>(), 1e-4);
  // Only the frozen steps condition: the prefix rows past d do not matter (the guided soft mask reads them).
  auto other_tail = q;
  other_tail.rtc->prefix = q.rtc->prefix.clone();
  other_tail.rtc->prefix.narrow(0, 6, 10).add_(0.5);
  EXPECT_TRUE(testing::AllClose(trained.policy->Act({other_tail}).actions[0], conditioned, 1e-6, 1e-6));
  // Delay 0 freezes nothing: the plain sampler.
  auto zero = trained.Query(1, 8, 0, 8);
  EXPECT_TRUE(testing::AllClose(trained.policy->Act({zero}).actions[0], plain, 1e-5, 1e-5));
}

TEST(RtcPolicyTrained, DelaysBeyondTheTrainedMaximumAreGuided) {
  RtcRig trained(/*beta=*/5.0, /*training_max_delay=*/4), guided(/*beta=*/5.0);
  auto q = trained.Query(2, 8, 6, 10);
  EXPECT_TRUE(testing::AllClose(trained.policy->Act({q}).actions[0], guided.policy->Act({q}).actions[0], 1e-5, 1e-5));
}

TEST(RtcPolicyTrained, MixedBatchEqualsOneByOne) {
  RtcRig rig(/*beta=*/5.0, /*training_max_delay=*/4);
  // Plain, conditioned (d 2 and 4), guided (d 6 > 4) and d = 0 in one batch.
  std::vector<PolicyQuery> batch = {testing::RandomQuery(*rig.policy, rig.text, 7), rig.Query(8, 8, 2, 8),
                                    rig.Query(9, 12, 6, 10), rig.Query(10, 4, 4, 12), rig.Query(11, 0, 0, 16)};
  auto batched = rig.policy->Act(batch).actions;
  for (size_t i = 0; i < batch.size(); ++i) {
    auto single = rig.policy->Act({batch[i]}).actions[0];
    EXPECT_TRUE(testing::AllClose(batched[static_cast<int64_t>(i)], single, 1e-5, 1e-5)) << "query " << i;
  }
  // Conditioned rows alone (no guided row: no backward pass) match too.
  std::vector<PolicyQuery> conditioned = {batch[1], batch[3], batch[0]};
  auto together = rig.policy->Act(conditioned).actions;
  for (size_t i = 0; i < conditioned.size(); ++i) {
    EXPECT_TRUE(
        testing::AllClose(together[static_cast<int64_t>(i)], rig.policy->Act({conditioned[i]}).actions[0], 1e-5, 1e-5))
        << "query " << i;
  }
}

TEST(RtcPolicy, BadRequestsAreRejectedWithTheQueryAndLimit) {
  RtcRig rig;
  auto q = rig.Query(1, 8, 10, 8);
  try {
    rig.policy->Act({testing::RandomQuery(*rig.policy, rig.text, 2), q});
    FAIL() << "expected invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_STREQ(e.what(), "query 1: rtc.delay 10 must be <= rtc.execution_horizon 8");
  }
}

}  // namespace
}  // namespace stwam
