// PyTorch parity of the flow head's blocks and of the whole velocity network (fixtures from
// tests/parity/gen_flow.py): forward output, input gradients and every parameter gradient, with random
// non-zero parameters, padded latent and text batches and junk in the padded rows.
#include <fcm/flow/transformer.hpp>

#include "parity/fixture.hpp"

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::parity::Fixture;

namespace {

Padding padding_of(const Fixture& fx, const std::string& tensor, const std::string& lengths) {
  return Padding(fx.shape(tensor)[1], fx.integers(lengths));
}

template <template <class> class Block>
void check_block_parity(const std::string& name) {
  const Fixture fx(name);
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    typename Block<T>::Config cfg;
    cfg.dim = fx.shape("x")[2];
    cfg.heads = 2;
    cfg.mlp_hidden = 16;
    Block<T> blk(cfg);
    fx.load_parameters<T>(blk);
    const Padding pad = padding_of(fx, "x", "lengths"), tpad = padding_of(fx, "memory", "text_lengths");
    typename Block<T>::Context ctx;
    const Matrix<T> y = blk.forward(fx.matrix("x").cast<T>(), pad, fx.matrix("c").cast<T>(),
                                    fx.matrix("memory").cast<T>(), tpad, nullptr, &ctx);
    Fixture::check_close(name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const auto g = blk.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close(name + " dx", g.dx.template cast<double>(), fx.matrix("dx"), tol);
    Fixture::check_close(name + " dc", g.dc.template cast<double>(), fx.matrix("dc"), tol);
    Fixture::check_close(name + " dmemory", g.dmemory.template cast<double>(), fx.matrix("dmemory"), tol);
    fx.check_parameter_grads<T>(blk, tol);

    // The inference path with cached K/V gives the same output.
    const Matrix<T> yc = blk.forward_cached(fx.matrix("x").cast<T>(), pad, fx.matrix("c").cast<T>(),
                                            blk.precompute_kv(fx.matrix("memory").cast<T>(), tpad));
    Fixture::check_close(name + " cached y", yc.template cast<double>(), fx.matrix("y"), tol);
  };
  SECTION("double") { run(double{}, 1e-10); }
  SECTION("float") { run(float{}, 2e-5); }
}

template <template <class> class Block>
void check_flow_parity(const std::string& name) {
  const Fixture fx(name);
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::FlowTransformerConfig cfg;
    cfg.latent_dim = fx.shape("z")[2];
    cfg.d_model = 16;
    cfg.depth = 2;
    cfg.heads = 2;
    cfg.text_dim = fx.shape("text")[2];
    cfg.max_len = 8;
    fcm::FlowTransformer<Block<T>> net(cfg);
    fx.load_parameters<T>(net);
    const Padding pad = padding_of(fx, "z", "lengths"), tpad = padding_of(fx, "text", "text_lengths");
    const Matrix<T> z = fx.matrix("z").cast<T>(), t = fx.matrix("t").cast<T>(), text = fx.matrix("text").cast<T>();
    typename fcm::FlowTransformer<Block<T>>::Context ctx;
    const Matrix<T> v = net.forward(z, pad, t, text, tpad, nullptr, &ctx);
    Fixture::check_close(name + " v", v.template cast<double>(), fx.matrix("v"), tol);
    const auto g = net.backward(ctx, fx.matrix("dv").cast<T>());
    Fixture::check_close(name + " dz", g.dz.template cast<double>(), fx.matrix("dz"), tol);
    Fixture::check_close(name + " dtext", g.dtext.template cast<double>(), fx.matrix("dtext"), tol);
    fx.check_parameter_grads<T>(net, tol);

    Matrix<T> vi;
    net.velocity(z, pad, t, net.prepare(text, tpad), vi);
    Fixture::check_close(name + " velocity()", vi.template cast<double>(), fx.matrix("v"), tol);
  };
  SECTION("double") { run(double{}, 1e-10); }
  SECTION("float") { run(float{}, 2e-5); }
}

}  // namespace

TEST_CASE("OrbitBlock matches the torch reference with padding, gradients included", "[parity][flow]") {
  check_block_parity<fcm::OrbitBlock>("flow_orbit_block");
}
TEST_CASE("NovaBlock matches the torch reference with padding, gradients included", "[parity][flow]") {
  check_block_parity<fcm::NovaBlock>("flow_nova_block");
}
TEST_CASE("FlowTransformer with Orbit blocks matches the torch reference: v, dz, dtext, every parameter gradient",
          "[parity][flow]") {
  check_flow_parity<fcm::OrbitBlock>("flow_transformer_orbit");
}
TEST_CASE("FlowTransformer with Nova blocks matches the torch reference: v, dz, dtext, every parameter gradient",
          "[parity][flow]") {
  check_flow_parity<fcm::NovaBlock>("flow_transformer_nova");
}
