// PyTorch parity of multi-view distillation (fixtures from tests/parity/gen_distill.py): the projection head
// against DINOHead behind masked mean pooling, and the 2 global + 4 local view loss against DINOLoss.
#include <fcm/repr/distill.hpp>

#include "parity/fixture.hpp"

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::parity::Fixture;

namespace {

Padding padding_of(const Fixture& fx, const std::string& lengths_key, Index rows) {
  const std::vector<Index> l = fx.integers(lengths_key);
  return Padding(rows / static_cast<Index>(l.size()), l);
}

template <class Body>
void both_precisions(Body&& body, double tol_double = 1e-11, double tol_float = 2e-5) {
  SECTION("double") { body(double{}, tol_double); }
  SECTION("float") { body(float{}, tol_float); }
}

void head_parity(const std::string& name, const fcm::ProjectionHeadConfig& cfg) {
  const Fixture fx(name);
  both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::ProjectionHead<T> head(cfg);
    fx.load_parameters<T>(head);
    const Matrix<double> x = fx.matrix("x");
    const Padding pad = padding_of(fx, "lengths", x.rows());
    typename fcm::ProjectionHead<T>::Context ctx;
    const Matrix<T> y = head.forward(x.cast<T>(), pad, &ctx);
    Fixture::check_close(name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dx = head.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close(name + " dx", dx.template cast<double>(), fx.matrix("dx"), tol);
    fx.check_parameter_grads<T>(head, tol);
  });
}

}  // namespace

TEST_CASE("ProjectionHead matches DINOHead (3 layers, weight-normalised prototypes) behind eq. 27 pooling", "[parity][distill]") {
  head_parity("distill_head", fcm::ProjectionHeadConfig{6, 8, 5, 9, 3, true});
}

TEST_CASE("ProjectionHead matches a 2-layer head with a plain prototype Linear", "[parity][distill]") {
  head_parity("distill_head_plain_2layers", fcm::ProjectionHeadConfig{6, 8, 5, 9, 2, false});
}

TEST_CASE("Multi-view distillation matches DINOLoss over 2 global + 4 local views through both heads", "[parity][distill]") {
  const Fixture fx("distill_multiview");
  const Index d = 5, K = 11, B = 3;
  const fcm::ProjectionHeadConfig hc{d, 8, 4, K};
  both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::ProjectionHead<T> student(hc), teacher(hc);
    fx.load_parameters<T>(student);
    fx.load_parameters<T>(teacher, "teacher.");
    fcm::MultiViewDistillation<T> mv(fcm::MultiViewDistillationConfig{K});
    mv.center() = fx.matrix("center").cast<T>();

    std::vector<Matrix<T>> tf, sf;
    std::vector<Padding> tp, sp;
    for (int i = 0; i < 2; ++i) {
      const Matrix<double> f = fx.matrix("tf" + std::to_string(i));
      tf.push_back(f.cast<T>());
      tp.push_back(padding_of(fx, "tl" + std::to_string(i), f.rows()));
    }
    for (int v = 0; v < 6; ++v) {
      const Matrix<double> f = fx.matrix("sf" + std::to_string(v));
      sf.push_back(f.cast<T>());
      sp.push_back(padding_of(fx, "sl" + std::to_string(v), f.rows()));
    }
    const double weight = fx.scalar("weight");
    const auto step = mv.step(student, teacher, tf, tp, sf, sp, weight);

    const Matrix<double> t_out = fx.matrix("teacher_out"), s_out = fx.matrix("student_out");
    for (int i = 0; i < 2; ++i)
      Fixture::check_close("teacher_out view " + std::to_string(i), step.teacher_out[i].template cast<double>(),
                           t_out.middleRows(i * B, B), tol);
    for (int v = 0; v < 6; ++v)
      Fixture::check_close("student_out view " + std::to_string(v), step.student_out[v].template cast<double>(),
                           s_out.middleRows(v * B, B), tol);
    Fixture::check_close("value", Matrix<double>::Constant(1, 1, static_cast<double>(step.value)),
                         fx.matrix("value"), tol);
    // gradients are of weight * value; compared divided by the weight so the tolerance is relative to O(1)
    for (int v = 0; v < 6; ++v)
      Fixture::check_close("d student features view " + std::to_string(v),
                           step.dfeatures[v].template cast<double>() / weight,
                           fx.matrix("dsf" + std::to_string(v)) / weight, tol);
    for (auto& [n, p] : fcm::named_parameters<T>(student))
      Fixture::check_close("grad." + n, p->grad.template cast<double>() / weight, fx.parameter("grad." + n) / weight,
                           tol);

    mv.update_center(step.teacher_out);
    Fixture::check_close("center_after", mv.center().template cast<double>(), fx.matrix("center_after"), tol);
  });
}
