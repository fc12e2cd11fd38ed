// gridrl's lightsim2grid algorithm plugin: lightsim2grid's own Newton-Raphson (NRAlgo, distributed slack,
// KLU), with a linear solver that does not refactorise a Jacobian it already holds the factors of.
//
// The rows of a lightsim2grid sweep all start from one voltage vector, so every row's first Jacobian is
// the same matrix (it depends on the voltages and the admittances only, not on the injections); with the
// chord method that is the only one a row factorises, and each row refactorises it again. Here a
// refactorisation of a matrix whose pattern and values are bitwise those last factorised is skipped:
// the factors it would produce are the ones held (same values, same pivot sequence), so every solve
// gives bitwise the same numbers as lightsim2grid's NR_KLU, and the counters (nb_refactorize) count
// only the refactorisations done. Built and loaded by gridrl.powerflow.native.
#include <cstring>
#include <memory>
#include <vector>

#include "AlgorithmRegistry.hpp"
#include "Solvers.hpp"

namespace gridrl {

using ls2g::EigenRefConstRealSpMat;
using ls2g::ErrorType;

class SharedFactorKLU final : public ls2g::LinearSolverPolicy<ls2g::KLULinearSolver> {
    using Base = ls2g::LinearSolverPolicy<ls2g::KLULinearSolver>;

  public:
    ErrorType reset() {
        held_ = false;
        return Base::reset();
    }
    ErrorType analyze(const EigenRefConstRealSpMat& J) {
        held_ = false;
        return Base::analyze(J);
    }
    ErrorType factorize(const EigenRefConstRealSpMat& J) { return remember(J, Base::factorize(J)); }
    ErrorType refactorize(const EigenRefConstRealSpMat& J) {
        if (held_ && same(J)) return ErrorType::NoError;
        return remember(J, Base::refactorize(J));
    }

  private:
    bool same(const EigenRefConstRealSpMat& J) const {
        const auto nnz = static_cast<std::size_t>(J.nonZeros());
        const auto outer = static_cast<std::size_t>(J.outerSize()) + 1;
        return J.isCompressed() && nnz == values_.size() && outer == outer_.size() &&
               std::memcmp(J.outerIndexPtr(), outer_.data(), outer * sizeof(int)) == 0 &&
               std::memcmp(J.innerIndexPtr(), inner_.data(), nnz * sizeof(int)) == 0 &&
               std::memcmp(J.valuePtr(), values_.data(), nnz * sizeof(double)) == 0;
    }
    ErrorType remember(const EigenRefConstRealSpMat& J, ErrorType result) {
        held_ = result == ErrorType::NoError && J.isCompressed();
        if (held_) {
            values_.assign(J.valuePtr(), J.valuePtr() + J.nonZeros());
            inner_.assign(J.innerIndexPtr(), J.innerIndexPtr() + J.nonZeros());
            outer_.assign(J.outerIndexPtr(), J.outerIndexPtr() + J.outerSize() + 1);
        }
        return result;
    }

    bool held_ = false;
    std::vector<double> values_;
    std::vector<int> inner_, outer_;
};

using NRSharedFactorKLU = ls2g::NRAlgo<SharedFactorKLU, ls2g::MultiSlackNRSystem>;

}  // namespace gridrl

static void register_gridrl_solvers(ls2g::PluginRegistrar& registrar) {
    registrar.add("gridrl.NR_KLU_shared_factor",
                  [] { return std::unique_ptr<ls2g::BaseAlgo>(new gridrl::NRSharedFactorKLU()); });
}

LS2G_PLUGIN_ENTRY(register_gridrl_solvers)
