// The Embree adapter: a bundle registered as user geometry next to triangle meshes (nbvh/embree_adapter.hpp).
#include <gtest/gtest.h>

#include <cstdlib>
#include <fstream>
#include <string>

#include <cmath>
#include <limits>
#include <memory>
#include <vector>

#include "nbvh/embree_adapter.hpp"

namespace {

const float kInf = std::numeric_limits<float>::infinity();

struct Quad {  // axis-aligned quad in a plane z = const
  float x0, x1, y0, y1, z;
};

unsigned add_quad(RTCDevice device, RTCScene scene, const Quad& q) {
  RTCGeometry g = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE);
  auto* v = static_cast<float*>(
      rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), 4));
  const float p[12] = {q.x0, q.y0, q.z, q.x1, q.y0, q.z, q.x1, q.y1, q.z, q.x0, q.y1, q.z};
  for (int i = 0; i < 12; ++i) v[i] = p[i];
  auto* idx = static_cast<unsigned*>(
      rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), 2));
  const unsigned t[6] = {0, 1, 2, 0, 2, 3};
  for (int i = 0; i < 6; ++i) idx[i] = t[i];
  rtcCommitGeometry(g);
  const unsigned id = rtcAttachGeometry(scene, g);
  rtcReleaseGeometry(g);
  return id;
}

RTCRayHit make_ray(const float* o, const float* d, float tnear = 0.f, float tfar = kInf) {
  RTCRayHit rh{};
  rh.ray.org_x = o[0], rh.ray.org_y = o[1], rh.ray.org_z = o[2];
  rh.ray.dir_x = d[0], rh.ray.dir_y = d[1], rh.ray.dir_z = d[2];
  rh.ray.tnear = tnear;
  rh.ray.tfar = tfar;
  rh.ray.mask = 0xffffffffu;
  rh.ray.flags = 0;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.primID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
  return rh;
}

class EmbreeAdapter : public ::testing::Test {
 protected:
  void SetUp() override {
    // A trained bundle: $NBVH_TEST_BUNDLE (scripts/test.sh trains one), else the build-time default.
    const char* env = std::getenv("NBVH_TEST_BUNDLE");
    const std::string path = env ? env : NBVH_SAMPLE_BUNDLE;
    if (!std::ifstream(path).good()) GTEST_SKIP() << "no trained bundle at " << path << " (scripts/test.sh writes one)";
    nbvh::OpenOptions opt;
    opt.threads = 1;
    runtime = std::shared_ptr<nbvh::Runtime>(nbvh::Runtime::open(path, opt));
    device = rtcNewDevice("threads=1");
    ASSERT_NE(device, nullptr);
    const nbvh_bundle_info info = runtime->info();
    for (int c = 0; c < 3; ++c) {
      lo[c] = info.bounds_min[c];
      hi[c] = info.bounds_max[c];
      ext[c] = hi[c] - lo[c];
    }
    const float cx = 0.5f * (lo[0] + hi[0]), cy = 0.5f * (lo[1] + hi[1]);
    // Lower half of the view: a front quad (in front of the bundle) on the left, a back quad (behind it) on the
    // right; both stick out of the bundle's box (triangles only there). Upper half: the bundle alone.
    front = {lo[0] - 0.5f * ext[0], cx, lo[1] - 0.5f * ext[1], cy, hi[2] + 0.25f * ext[2]};
    back = {cx, hi[0] + 0.5f * ext[0], lo[1] - 0.5f * ext[1], cy, lo[2] - 0.25f * ext[2]};
    // Rays: a grid over the box's xy widened by 60 %, from in front (z beyond the box) looking down -z.
    const int n = 48;
    for (int j = 0; j < n; ++j)
      for (int i = 0; i < n; ++i) {
        const float x = lo[0] - 0.6f * ext[0] + (i + 0.5f) / n * 2.2f * ext[0];
        const float y = lo[1] - 0.6f * ext[1] + (j + 0.5f) / n * 2.2f * ext[1];
        origins.insert(origins.end(), {x, y, hi[2] + 2.f * ext[2]});
        directions.insert(directions.end(), {0.f, 0.f, -1.f});
      }
    count = origins.size() / 3;
    neural.resize(count);
    nbvh::Rays rays;
    rays.origins = origins.data();
    rays.directions = directions.data();
    rays.count = count;
    runtime->closest_hit(rays, neural.data());
  }
  void TearDown() override {
    if (device) rtcReleaseDevice(device);
  }

  std::shared_ptr<nbvh::Runtime> runtime;
  RTCDevice device = nullptr;
  float lo[3], hi[3], ext[3];
  Quad front{}, back{};
  std::vector<float> origins, directions;
  std::vector<nbvh_hit> neural;
  std::size_t count = 0;
};

TEST_F(EmbreeAdapter, ClosestOfNeuralAndTriangles) {
  // Triangle-only reference scene.
  RTCScene tri_scene = rtcNewScene(device);
  add_quad(device, tri_scene, front);
  add_quad(device, tri_scene, back);
  rtcCommitScene(tri_scene);

  RTCScene scene = rtcNewScene(device);
  const unsigned front_id = add_quad(device, scene, front);
  const unsigned back_id = add_quad(device, scene, back);
  nbvh::embree::NeuralGeometry geom(device, runtime);
  const unsigned neural_id = geom.attach(scene);
  rtcCommitScene(scene);
  EXPECT_NE(neural_id, front_id);
  EXPECT_NE(neural_id, back_id);

  int only_tri = 0, only_neural = 0, tri_wins = 0, neural_wins = 0, none = 0;
  for (std::size_t r = 0; r < count; ++r) {
    const float* o = &origins[3 * r];
    const float* d = &directions[3 * r];
    RTCIntersectContext plain;
    rtcInitIntersectContext(&plain);
    RTCRayHit ref = make_ray(o, d);
    rtcIntersect1(tri_scene, &plain, &ref);
    const bool tri_hit = ref.hit.geomID != RTC_INVALID_GEOMETRY_ID;
    const nbvh_hit& nh = neural[r];

    nbvh::embree::HitAttributes attr;
    nbvh::embree::IntersectContext ctx(&attr);
    RTCRayHit rh = make_ray(o, d);
    rtcIntersect1(scene, ctx.embree(), &rh);

    RTCRay occ = make_ray(o, d).ray;
    rtcOccluded1(scene, ctx.embree(), &occ);
    EXPECT_EQ(occ.tfar == -kInf, tri_hit || nh.hit) << "ray " << r;

    if (!tri_hit && !nh.hit) {
      ++none;
      EXPECT_EQ(rh.hit.geomID, RTC_INVALID_GEOMETRY_ID) << "ray " << r;
      EXPECT_EQ(rh.ray.tfar, kInf);
      continue;
    }
    const bool neural_closer = nh.hit && (!tri_hit || nh.t < ref.ray.tfar);
    if (neural_closer) {
      (tri_hit ? neural_wins : only_neural)++;
      ASSERT_EQ(rh.hit.geomID, neural_id) << "ray " << r;
      EXPECT_EQ(rh.ray.tfar, nh.t) << "ray " << r;  // bit for bit the runtime's answer
      EXPECT_EQ(rh.hit.primID, 0u);
      EXPECT_EQ(rh.hit.u, 0.f);
      EXPECT_EQ(rh.hit.v, 0.f);
      EXPECT_NEAR(rh.hit.Ng_x, nh.normal[0], 1e-6f);
      EXPECT_NEAR(rh.hit.Ng_y, nh.normal[1], 1e-6f);
      EXPECT_NEAR(rh.hit.Ng_z, nh.normal[2], 1e-6f);
      for (int c = 0; c < 3; ++c) EXPECT_EQ(attr.albedo[c], nh.albedo[c]) << "ray " << r;
    } else {
      (nh.hit ? tri_wins : only_tri)++;
      // Exactly Embree's triangle answer.
      EXPECT_EQ(rh.hit.geomID, ref.hit.geomID) << "ray " << r;
      EXPECT_EQ(rh.hit.primID, ref.hit.primID);
      EXPECT_EQ(rh.ray.tfar, ref.ray.tfar);
      EXPECT_EQ(rh.hit.u, ref.hit.u);
      EXPECT_EQ(rh.hit.v, ref.hit.v);
      EXPECT_EQ(rh.hit.Ng_x, ref.hit.Ng_x);
      EXPECT_EQ(rh.hit.Ng_y, ref.hit.Ng_y);
      EXPECT_EQ(rh.hit.Ng_z, ref.hit.Ng_z);
    }
  }
  // Every case is exercised.
  EXPECT_GT(only_tri, 0);
  EXPECT_GT(only_neural, 0);
  EXPECT_GT(tri_wins, 0);
  EXPECT_GT(neural_wins, 0);
  EXPECT_GT(none, 0);
  EXPECT_EQ(geom.failures(), 0u);
  rtcReleaseScene(scene);
  rtcReleaseScene(tri_scene);
}

// The two-pass BatchIntersector gives exactly the per-ray callbacks' answers (neural and triangle geometry mixed,
// clipped intervals, a scaled second instance of the bundle), with albedo per ray; occlusion likewise.
TEST_F(EmbreeAdapter, BatchIntersectorEqualsThePerRayCallbacks) {
  RTCScene scene = rtcNewScene(device);
  add_quad(device, scene, front);
  add_quad(device, scene, back);
  nbvh::embree::NeuralGeometry geom(device, runtime);
  const unsigned neural_id = geom.attach(scene);
  nbvh::embree::GeometryOptions moved;  // a second copy, shifted half a box along x and scaled by 0.8
  moved.transform = {0.8f, 0, 0, 0.5f * ext[0], 0, 0.8f, 0, 0, 0, 0, 0.8f, 0, 0, 0, 0, 1};
  nbvh::embree::NeuralGeometry second(device, runtime, moved);
  const unsigned second_id = second.attach(scene);
  rtcCommitScene(scene);
  std::vector<RTCRayHit> batch(count), single(count);
  std::vector<RTCRay> occ_batch(count);
  std::vector<nbvh::embree::HitAttributes> attr(count);
  for (std::size_t r = 0; r < count; ++r) {
    const float tfar = r % 7 == 3 ? (neural[r].hit ? neural[r].t * 0.9f : 1.f) : kInf;  // some end before the hit
    batch[r] = single[r] = make_ray(&origins[3 * r], &directions[3 * r], r % 5 == 1 ? 0.5f : 0.f, tfar);
    occ_batch[r] = batch[r].ray;
  }
  for (unsigned threads : {1u, 2u}) {
    std::vector<RTCRayHit> rays = batch;
    std::vector<RTCRay> occ = occ_batch;
    nbvh::embree::BatchIntersector tracer(threads);
    tracer.intersect(scene, rays.data(), count, attr.data());
    EXPECT_GT(tracer.neural_queries(), count / 4);
    tracer.occluded(scene, occ.data(), count);
    EXPECT_EQ(tracer.failures(), 0u);
    int neural_hits = 0, second_hits = 0;
    for (std::size_t r = 0; r < count; ++r) {
      nbvh::embree::HitAttributes a;
      nbvh::embree::IntersectContext ctx(&a);
      RTCRayHit rh = single[r];
      rtcIntersect1(scene, ctx.embree(), &rh);
      ASSERT_EQ(rays[r].hit.geomID, rh.hit.geomID) << "ray " << r;
      EXPECT_EQ(rays[r].ray.tfar, rh.ray.tfar) << "ray " << r;
      EXPECT_EQ(rays[r].hit.primID, rh.hit.primID);
      EXPECT_EQ(rays[r].hit.Ng_x, rh.hit.Ng_x);
      EXPECT_EQ(rays[r].hit.Ng_y, rh.hit.Ng_y);
      EXPECT_EQ(rays[r].hit.Ng_z, rh.hit.Ng_z);
      EXPECT_EQ(rays[r].hit.u, rh.hit.u);
      EXPECT_EQ(rays[r].hit.instID[0], rh.hit.instID[0]);
      if (rh.hit.geomID == neural_id || rh.hit.geomID == second_id) {
        (rh.hit.geomID == neural_id ? neural_hits : second_hits)++;
        for (int c = 0; c < 3; ++c) EXPECT_EQ(attr[r].albedo[c], a.albedo[c]) << "ray " << r;
      }
      RTCRay o = single[r].ray;
      rtcOccluded1(scene, ctx.embree(), &o);
      EXPECT_EQ(occ[r].tfar, o.tfar) << "ray " << r;
    }
    EXPECT_GT(neural_hits, 0);
    EXPECT_GT(second_hits, 0);
  }
  rtcReleaseScene(scene);
}

TEST_F(EmbreeAdapter, RespectsTnearTfar) {
  RTCScene scene = rtcNewScene(device);
  nbvh::embree::NeuralGeometry geom(device, runtime);
  geom.attach(scene);
  rtcCommitScene(scene);
  int checked = 0;
  for (std::size_t r = 0; r < count; ++r) {
    if (!neural[r].hit) continue;
    const float t = neural[r].t;
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    RTCRayHit before = make_ray(&origins[3 * r], &directions[3 * r], 0.f, t * 0.5f);  // ends before the hit
    rtcIntersect1(scene, &ctx, &before);
    EXPECT_EQ(before.hit.geomID, RTC_INVALID_GEOMETRY_ID) << "ray " << r;
    EXPECT_EQ(before.ray.tfar, t * 0.5f);
    // The same answer as the runtime with the same interval.
    const float tmin = t * 0.25f, tmax = t * 4.f;
    nbvh_hit expect;
    nbvh::Rays rays;
    rays.origins = &origins[3 * r];
    rays.directions = &directions[3 * r];
    rays.tmin = &tmin;
    rays.tmax = &tmax;
    rays.count = 1;
    runtime->closest_hit(rays, &expect);
    RTCRayHit rh = make_ray(&origins[3 * r], &directions[3 * r], tmin, tmax);
    rtcIntersect1(scene, &ctx, &rh);
    EXPECT_EQ(rh.hit.geomID != RTC_INVALID_GEOMETRY_ID, expect.hit != 0);
    if (expect.hit) {
      EXPECT_EQ(rh.ray.tfar, expect.t);
    }
    ++checked;
  }
  EXPECT_GT(checked, 0);
  rtcReleaseScene(scene);
}

TEST_F(EmbreeAdapter, TransformAndPackets) {
  // A uniform scale by 2 (exact in float both ways): world ray (2o, 2d) gives the object ray (o, d), same t.
  nbvh::embree::GeometryOptions opt;
  opt.transform = {2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 1};
  RTCScene scene = rtcNewScene(device);
  nbvh::embree::NeuralGeometry geom(device, runtime, opt);
  const unsigned id = geom.attach(scene);
  rtcCommitScene(scene);
  float wl[3], wu[3];
  geom.world_bounds(wl, wu);
  for (int c = 0; c < 3; ++c) {
    EXPECT_LE(wl[c], 2 * lo[c]);
    EXPECT_GE(wu[c], 2 * hi[c]);
  }
  for (std::size_t base = 0; base + 4 <= count; base += 4) {
    RTCRayHit4 p{};
    int valid[4] = {-1, -1, -1, -1};
    for (int k = 0; k < 4; ++k) {
      const float* o = &origins[3 * (base + k)];
      const float* d = &directions[3 * (base + k)];
      p.ray.org_x[k] = 2 * o[0], p.ray.org_y[k] = 2 * o[1], p.ray.org_z[k] = 2 * o[2];
      p.ray.dir_x[k] = 2 * d[0], p.ray.dir_y[k] = 2 * d[1], p.ray.dir_z[k] = 2 * d[2];
      p.ray.tnear[k] = 0.f;
      p.ray.tfar[k] = kInf;
      p.ray.mask[k] = 0xffffffffu;
      p.hit.geomID[k] = RTC_INVALID_GEOMETRY_ID;
    }
    nbvh::embree::HitAttributes attr[4];
    nbvh::embree::IntersectContext ctx(attr, 4);
    rtcIntersect4(valid, scene, ctx.embree(), &p);
    for (int k = 0; k < 4; ++k) {
      const nbvh_hit& nh = neural[base + k];
      ASSERT_EQ(p.hit.geomID[k] == id, nh.hit != 0) << "ray " << base + k;
      if (!nh.hit) continue;
      EXPECT_EQ(p.ray.tfar[k], nh.t);
      EXPECT_NEAR(p.hit.Ng_x[k], nh.normal[0], 1e-6f);
      EXPECT_NEAR(p.hit.Ng_y[k], nh.normal[1], 1e-6f);
      EXPECT_NEAR(p.hit.Ng_z[k], nh.normal[2], 1e-6f);
      for (int c = 0; c < 3; ++c) EXPECT_EQ(attr[k].albedo[c], nh.albedo[c]);
    }
  }
  rtcReleaseScene(scene);
}

TEST_F(EmbreeAdapter, RejectsBadArguments) {
  nbvh::embree::GeometryOptions opt;
  opt.transform = {1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};  // singular
  EXPECT_THROW(nbvh::embree::NeuralGeometry(device, runtime, opt), nbvh::Error);
  opt = {};
  opt.transform[12] = 1.f;  // projective
  EXPECT_THROW(nbvh::embree::NeuralGeometry(device, runtime, opt), nbvh::Error);
  opt = {};
  opt.lod = int(runtime->lod_count());
  EXPECT_THROW(nbvh::embree::NeuralGeometry(device, runtime, opt), nbvh::Error);
  EXPECT_THROW(nbvh::embree::NeuralGeometry(device, nullptr), nbvh::Error);
  // Move keeps the geometry alive and usable.
  nbvh::embree::NeuralGeometry a(device, runtime);
  nbvh::embree::NeuralGeometry b(std::move(a));
  RTCScene scene = rtcNewScene(device);
  b.attach(scene);
  rtcCommitScene(scene);
  rtcReleaseScene(scene);
}

}  // namespace

namespace {

TEST_F(EmbreeAdapter, AlbedoGoesToTheQueryingContextOnly) {
  RTCScene scene = rtcNewScene(device);
  nbvh::embree::NeuralGeometry geom(device, runtime);
  const unsigned id = geom.attach(scene);
  rtcCommitScene(scene);
  std::size_t r = 0;
  while (r < count && !neural[r].hit) ++r;
  ASSERT_LT(r, count);
  nbvh::embree::HitAttributes older_slot, newer_slot;
  nbvh::embree::IntersectContext older(&older_slot);
  {
    nbvh::embree::IntersectContext newer(&newer_slot);
    RTCRayHit rh = make_ray(&origins[3 * r], &directions[3 * r]);
    rtcIntersect1(scene, older.embree(), &rh);  // the older of two live contexts
    ASSERT_EQ(rh.hit.geomID, id);
  }
  for (int c = 0; c < 3; ++c) {
    EXPECT_EQ(older_slot.albedo[c], neural[r].albedo[c]);
    EXPECT_EQ(newer_slot.albedo[c], 0.f);
  }
  // After `newer` is gone, `older` is still found; a plain context reports nothing (and is not read past its end).
  nbvh::embree::HitAttributes again;
  nbvh::embree::IntersectContext ctx(&again);
  EXPECT_EQ(nbvh::embree::IntersectContext::from(older.embree()), &older);
  EXPECT_EQ(nbvh::embree::IntersectContext::from(ctx.embree()), &ctx);
  RTCIntersectContext plain;
  rtcInitIntersectContext(&plain);
  EXPECT_EQ(nbvh::embree::IntersectContext::from(&plain), nullptr);
  rtcReleaseScene(scene);
}

}  // namespace
