// Generate reference outputs of ViSP's classical IBVS law (vpServo) for the
// vservo servo crate's tests (servo/tests/visp_reference.rs).
//
// For a fixed, seeded set of cases this builds n (4..16) current point
// features s = (x, y) with depth Z and desired features s* = (x*, y*) with
// depth Z*, configures
//
//   vpServo::EYEINHAND_CAMERA, interaction CURRENT | DESIRED | MEAN,
//   inversion PSEUDO_INVERSE, constant gain lambda,
//
// calls computeControlLaw() once on a fresh task and records
//   v = -lambda * L^+ * e,  e = s - s*,  L = the interaction matrix used
// (CURRENT: L(s, Z); DESIRED: L(s*, Z*); MEAN: 0.5 * (L(s, Z) + L(s*, Z*))).
//
// Geometry: desired features are a perturbed rectangle (x in about
// [-0.4, 0.4], y in about [-0.3, 0.3]) plus, for n > 4, extra points in
// general position; desired depths come from a slightly tilted, offset plane
// plus per-point relief. The 3-D points are moved by a small random rigid
// motion to obtain the current view, so s and s* are geometrically consistent.
// Cases are rejected unless all depths are in [0.3, 2] m, all points are in
// the field of view, and the interaction matrix used has full rank 6 with a
// moderate condition number.
//
// Usage: gen_visp_reference [out.json]   (default: stdout)
// Timing of computeControlLaw() for a 4-point CURRENT case goes to stderr.

#include <visp3/core/vpColVector.h>
#include <visp3/core/vpConfig.h>
#include <visp3/core/vpMatrix.h>
#include <visp3/visual_features/vpFeaturePoint.h>
#include <visp3/vs/vpServo.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#define VREF_STR_(x) #x
#define VREF_STR(x) VREF_STR_(x)

namespace {

const std::uint32_t kSeed = 20240611u;

// Deterministic uniform in [0, 1): raw 32-bit mt19937 output (fully specified
// by the standard), not std::uniform_real_distribution (implementation-defined).
struct Rng {
  std::mt19937 gen;
  explicit Rng(std::uint32_t seed) : gen(seed) {}
  double u() { return static_cast<double>(gen()) / 4294967296.0; }
  double range(double a, double b) { return a + (b - a) * u(); }
  int irange(int a, int b) { return a + static_cast<int>(gen() % static_cast<std::uint32_t>(b - a + 1)); }
};

struct Case {
  std::string choice; // "current" | "desired" | "mean"
  double lambda;
  std::vector<double> x, y, Z;    // current
  std::vector<double> xd, yd, Zd; // desired
};

// Rotation matrix from a rotation vector (Rodrigues), row-major 3x3.
void rodrigues(double rx, double ry, double rz, double R[9]) {
  double th = std::sqrt(rx * rx + ry * ry + rz * rz);
  if (th < 1e-12) {
    for (int i = 0; i < 9; ++i) R[i] = (i % 4 == 0) ? 1.0 : 0.0;
    return;
  }
  double kx = rx / th, ky = ry / th, kz = rz / th;
  double c = std::cos(th), s = std::sin(th), v = 1.0 - c;
  R[0] = c + kx * kx * v;      R[1] = kx * ky * v - kz * s; R[2] = kx * kz * v + ky * s;
  R[3] = ky * kx * v + kz * s; R[4] = c + ky * ky * v;      R[5] = ky * kz * v - kx * s;
  R[6] = kz * kx * v - ky * s; R[7] = kz * ky * v + kx * s; R[8] = c + kz * kz * v;
}

vpMatrix pointInteraction(const std::vector<double> &x, const std::vector<double> &y, const std::vector<double> &Z) {
  size_t n = x.size();
  vpMatrix L(static_cast<unsigned int>(2 * n), 6);
  for (size_t i = 0; i < n; ++i) {
    vpFeaturePoint p;
    p.buildFrom(x[i], y[i], Z[i]);
    vpMatrix Li = p.interaction();
    for (unsigned int r = 0; r < 2; ++r)
      for (unsigned int c = 0; c < 6; ++c) L[static_cast<unsigned int>(2 * i) + r][c] = Li[r][c];
  }
  return L;
}

bool wellConditioned(const vpMatrix &L) {
  vpColVector sv;
  vpMatrix Lp;
  L.pseudoInverse(Lp, sv, 1e-12);
  double smax = sv[0], smin = sv[0];
  for (unsigned int i = 0; i < sv.getRows(); ++i) {
    smax = std::max(smax, sv[i]);
    smin = std::min(smin, sv[i]);
  }
  return sv.getRows() == 6 && smin > 1e-3 && smax / smin < 200.0;
}

bool tryMakeCase(Rng &rng, int n, const std::string &choice, Case &out) {
  out = Case();
  out.choice = choice;
  out.lambda = rng.range(0.1, 1.0);

  // Desired image points: perturbed rectangle, then extra points in general position.
  double sx = rng.range(0.75, 1.0), sy = rng.range(0.75, 1.0);
  double cx = rng.range(-0.05, 0.05), cy = rng.range(-0.05, 0.05);
  const double corner[4][2] = {{-0.4, -0.3}, {0.4, -0.3}, {0.4, 0.3}, {-0.4, 0.3}};
  for (int i = 0; i < 4; ++i) {
    out.xd.push_back(cx + sx * corner[i][0] + rng.range(-0.04, 0.04));
    out.yd.push_back(cy + sy * corner[i][1] + rng.range(-0.03, 0.03));
  }
  int guard = 0;
  while (static_cast<int>(out.xd.size()) < n) {
    if (++guard > 10000) return false;
    double px = rng.range(-0.4, 0.4), py = rng.range(-0.3, 0.3);
    bool ok = true;
    for (size_t j = 0; j < out.xd.size(); ++j) {
      double dx = px - out.xd[j], dy = py - out.yd[j];
      if (dx * dx + dy * dy < 0.06 * 0.06) { ok = false; break; }
    }
    if (ok) { out.xd.push_back(px); out.yd.push_back(py); }
  }

  // Desired depths: tilted plane Z = Z0 + a x + b y, plus relief.
  double Z0 = rng.range(0.5, 1.6), a = rng.range(-0.3, 0.3), b = rng.range(-0.3, 0.3);
  for (int i = 0; i < n; ++i) {
    double Zi = Z0 * (1.0 + a * out.xd[i] + b * out.yd[i]) + rng.range(-0.08, 0.08);
    out.Zd.push_back(Zi);
  }

  // Current view: small rigid motion of the desired-frame 3-D points.
  double rmax = 0.25; // rad (~14 deg) per axis
  double R[9];
  rodrigues(rng.range(-rmax, rmax), rng.range(-rmax, rmax), rng.range(-rmax, rmax), R);
  double tx = rng.range(-0.15, 0.15), ty = rng.range(-0.15, 0.15), tz = rng.range(-0.3, 0.3);
  for (int i = 0; i < n; ++i) {
    double X = out.xd[i] * out.Zd[i], Y = out.yd[i] * out.Zd[i], Zs = out.Zd[i];
    double Xc = R[0] * X + R[1] * Y + R[2] * Zs + tx;
    double Yc = R[3] * X + R[4] * Y + R[5] * Zs + ty;
    double Zc = R[6] * X + R[7] * Y + R[8] * Zs + tz;
    if (!(Zc > 0.3 && Zc < 2.0)) return false;
    out.x.push_back(Xc / Zc);
    out.y.push_back(Yc / Zc);
    out.Z.push_back(Zc);
  }

  for (int i = 0; i < n; ++i) {
    if (!(out.Zd[i] > 0.3 && out.Zd[i] < 2.0)) return false;
    if (std::fabs(out.x[i]) > 0.6 || std::fabs(out.y[i]) > 0.45) return false;
  }
  vpMatrix Lc = pointInteraction(out.x, out.y, out.Z);
  vpMatrix Ld = pointInteraction(out.xd, out.yd, out.Zd);
  vpMatrix Lm = (Lc + Ld) / 2;
  return wellConditioned(Lc) && wellConditioned(Ld) && wellConditioned(Lm);
}

vpServo::vpServoIteractionMatrixType choiceType(const std::string &c) {
  if (c == "desired") return vpServo::DESIRED;
  if (c == "mean") return vpServo::MEAN;
  return vpServo::CURRENT;
}

void writeArray(std::ostream &os, const vpColVector &v) {
  os << "[";
  for (unsigned int i = 0; i < v.getRows(); ++i) os << (i ? ", " : "") << v[i];
  os << "]";
}

void writeArray(std::ostream &os, const std::vector<double> &v) {
  os << "[";
  for (size_t i = 0; i < v.size(); ++i) os << (i ? ", " : "") << v[i];
  os << "]";
}

void writePairs(std::ostream &os, const std::vector<double> &a, const std::vector<double> &b) {
  os << "[";
  for (size_t i = 0; i < a.size(); ++i) os << (i ? ", " : "") << "[" << a[i] << ", " << b[i] << "]";
  os << "]";
}

void runCase(const Case &c, std::ostream &os) {
  size_t n = c.x.size();
  std::vector<vpFeaturePoint> p(n), pd(n);
  vpServo task;
  task.setServo(vpServo::EYEINHAND_CAMERA);
  task.setInteractionMatrixType(choiceType(c.choice), vpServo::PSEUDO_INVERSE);
  task.setLambda(c.lambda);
  for (size_t i = 0; i < n; ++i) {
    p[i].buildFrom(c.x[i], c.y[i], c.Z[i]);
    pd[i].buildFrom(c.xd[i], c.yd[i], c.Zd[i]);
    task.addFeature(p[i], pd[i]);
  }
  vpColVector v = task.computeControlLaw();
  vpColVector e = task.getError();
  vpMatrix L = task.getInteractionMatrix();

  os << "    {\n";
  os << "      \"interaction_choice\": \"" << c.choice << "\",\n";
  os << "      \"lambda\": " << c.lambda << ",\n";
  os << "      \"features\": ";
  writePairs(os, c.x, c.y);
  os << ",\n      \"desired\": ";
  writePairs(os, c.xd, c.yd);
  os << ",\n      \"depths\": ";
  writeArray(os, c.Z);
  os << ",\n      \"desired_depths\": ";
  writeArray(os, c.Zd);
  os << ",\n      \"v\": ";
  writeArray(os, v);
  os << ",\n      \"error\": ";
  writeArray(os, e);
  os << ",\n      \"interaction\": [";
  for (unsigned int r = 0; r < L.getRows(); ++r) {
    os << (r ? ",\n        " : "\n        ") << "[";
    for (unsigned int k = 0; k < L.getCols(); ++k) os << (k ? ", " : "") << L[r][k];
    os << "]";
  }
  os << "\n      ]\n    }";
}

// Median ns per computeControlLaw() over 100000 calls, measured as 1000
// batches of 100 back-to-back calls (avoids per-call clock overhead).
double timeControlLaw(const Case &c) {
  size_t n = c.x.size();
  std::vector<vpFeaturePoint> p(n), pd(n);
  vpServo task;
  task.setServo(vpServo::EYEINHAND_CAMERA);
  task.setInteractionMatrixType(vpServo::CURRENT, vpServo::PSEUDO_INVERSE);
  task.setLambda(c.lambda);
  for (size_t i = 0; i < n; ++i) {
    p[i].buildFrom(c.x[i], c.y[i], c.Z[i]);
    pd[i].buildFrom(c.xd[i], c.yd[i], c.Zd[i]);
    task.addFeature(p[i], pd[i]);
  }
  volatile double sink = 0.0;
  for (int w = 0; w < 2000; ++w) sink = sink + task.computeControlLaw()[0]; // warm-up
  const int batches = 1000, per = 100;
  std::vector<double> ns(batches);
  for (int bi = 0; bi < batches; ++bi) {
    auto t0 = std::chrono::steady_clock::now();
    for (int k = 0; k < per; ++k) sink = sink + task.computeControlLaw()[0];
    auto t1 = std::chrono::steady_clock::now();
    ns[bi] = std::chrono::duration<double, std::nano>(t1 - t0).count() / per;
  }
  std::sort(ns.begin(), ns.end());
  (void)sink;
  return 0.5 * (ns[batches / 2 - 1] + ns[batches / 2]);
}

} // namespace

int main(int argc, char **argv) {
  Rng rng(kSeed);
  std::vector<Case> cases;

  struct Spec { const char *choice; int count; };
  const Spec specs[] = {{"current", 40}, {"desired", 10}, {"mean", 10}};
  for (const Spec &s : specs) {
    for (int i = 0; i < s.count; ++i) {
      // current: n cycles 4..16 with extra weight on 4 (the common case);
      // desired / mean: n random in 4..16, first one is 4.
      int n;
      if (std::string(s.choice) == "current")
        n = (i % 4 == 0) ? 4 : 4 + (i % 13);
      else
        n = (i == 0) ? 4 : rng.irange(4, 16);
      Case c;
      int attempts = 0;
      while (!tryMakeCase(rng, n, s.choice, c)) {
        if (++attempts > 100000) {
          std::cerr << "could not generate a well-conditioned case\n";
          return 1;
        }
      }
      cases.push_back(c);
    }
  }

  std::ostringstream os;
  os << std::setprecision(17);
  os << "{\n";
  os << "  \"visp_version\": \"" << VREF_STR(VISP_VERSION) << "\",\n";
  os << "  \"generator\": \"tools/visp_reference/gen_visp_reference.cpp\",\n";
  os << "  \"seed\": " << kSeed << ",\n";
  os << "  \"servo\": \"EYEINHAND_CAMERA\",\n";
  os << "  \"inversion\": \"PSEUDO_INVERSE\",\n";
  os << "  \"feature\": \"vpFeaturePoint\",\n";
  os << "  \"cases\": [\n";
  for (size_t i = 0; i < cases.size(); ++i) {
    runCase(cases[i], os);
    os << (i + 1 < cases.size() ? ",\n" : "\n");
  }
  os << "  ]\n}\n";

  if (argc > 1) {
    std::ofstream f(argv[1]);
    if (!f) {
      std::cerr << "cannot open " << argv[1] << "\n";
      return 1;
    }
    f << os.str();
  } else {
    std::cout << os.str();
  }
  std::cerr << "wrote " << cases.size() << " cases (ViSP " << VREF_STR(VISP_VERSION) << ")\n";

  // Timing on the first 4-point CURRENT case.
  for (const Case &c : cases) {
    if (c.choice == "current" && c.x.size() == 4) {
      double med = timeControlLaw(c);
      std::cerr << std::fixed << std::setprecision(1)
                << "computeControlLaw() 4-point CURRENT: median " << med
                << " ns/call (100000 calls = 1000 batches x 100)\n";
      break;
    }
  }
  return 0;
}
