"""The paper's dehazing generator and discriminator in PyTorch + torchvision, written from
docs/../shared/design/dehaze-gan.md (our own code, not the authors'), with the seeded weights
the Rust tests rebuild. Imported by make_dehaze_goldens.py and convert_state_dict users."""
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision


class BottleneckBlock(nn.Module):
    def __init__(self, c_in, c_out):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, 4 * c_out, 1, bias=False)
        self.conv2 = nn.Conv2d(4 * c_out, c_out, 3, padding=1, bias=False)

    def forward(self, x):
        return torch.cat([x, self.conv2(F.relu(self.conv1(F.relu(x))))], 1)


class TransitionBlock(nn.Module):
    def __init__(self, c_in, c_out):
        super().__init__()
        self.conv1 = nn.ConvTranspose2d(c_in, c_out, 1, stride=1, bias=False)

    def forward(self, x):
        return F.interpolate(self.conv1(F.relu(x)), scale_factor=2, mode="nearest")


class BasicResBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1, bias=False)

    def forward(self, x):
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class Generator(nn.Module):
    def __init__(self):
        super().__init__()
        f = torchvision.models.densenet121(weights=None).features
        self.conv0, self.relu0, self.pool0 = f.conv0, f.relu0, f.pool0
        self.dense_block1, self.trans_block1 = f.denseblock1, f.transition1
        self.dense_block2, self.trans_block2 = f.denseblock2, f.transition2
        self.dense_block3, self.trans_block3 = f.denseblock3, f.transition3
        self.res31, self.res32 = BasicResBlock(512), BasicResBlock(512)
        self.dense_block4, self.trans_block4 = BottleneckBlock(512, 256), TransitionBlock(768, 128)
        self.res41, self.res42 = BasicResBlock(387), BasicResBlock(387)
        self.dense_block5, self.trans_block5 = BottleneckBlock(387, 256), TransitionBlock(643, 128)
        self.res51, self.res52 = BasicResBlock(259), BasicResBlock(259)
        self.dense_block6, self.trans_block6 = BottleneckBlock(259, 128), TransitionBlock(387, 64)
        self.res61, self.res62 = BasicResBlock(67), BasicResBlock(67)
        self.dense_block7, self.trans_block7 = BottleneckBlock(67, 64), TransitionBlock(131, 32)
        self.res71, self.res72 = BasicResBlock(35), BasicResBlock(35)
        self.dense_block8, self.trans_block8 = BottleneckBlock(35, 32), TransitionBlock(67, 16)
        self.conv_refin = nn.Conv2d(19, 20, 3, padding=1)
        self.refout = nn.Conv2d(20, 3, 3, padding=1)

    def forward(self, x):
        x0 = self.pool0(self.relu0(self.conv0(x)))
        x1 = self.trans_block1(self.dense_block1(x0))
        x2 = self.trans_block2(self.dense_block2(x1))
        x3 = self.trans_block3(self.dense_block3(x2))
        x3 = self.res32(self.res31(x3))
        x4 = self.trans_block4(self.dense_block4(x3))
        x42 = self.res42(self.res41(torch.cat([x4, x2, F.avg_pool2d(x, 16)], 1)))
        x5 = self.trans_block5(self.dense_block5(x42))
        x52 = self.res52(self.res51(torch.cat([x5, x1, F.avg_pool2d(x, 8)], 1)))
        x6 = self.trans_block6(self.dense_block6(x52))
        x62 = self.res62(self.res61(torch.cat([x6, F.avg_pool2d(x, 4)], 1)))
        x7 = self.trans_block7(self.dense_block7(x62))
        x72 = self.res72(self.res71(torch.cat([x7, F.avg_pool2d(x, 2)], 1)))
        x8 = self.trans_block8(self.dense_block8(x72))
        y = F.leaky_relu(self.conv_refin(torch.cat([x8, x], 1)), 0.2)
        return torch.tanh(self.refout(y))


class DBlock(nn.Module):
    def __init__(self, c_in, c_out):
        super().__init__()
        self.main = nn.Sequential(nn.Conv2d(c_in, c_out, 3, 2, 1, bias=False), nn.BatchNorm2d(c_out),
                                  nn.LeakyReLU(0.2))

    def forward(self, x):
        return self.main(x)


class Discriminator(nn.Module):
    """PatchGAN (the code's form) or, with fc_input=(H, W), the text's fully connected head."""

    def __init__(self, fc_input=None):
        super().__init__()
        layers = [nn.Conv2d(3, 36, 4, 2, 1, bias=False), nn.LeakyReLU(0.2),
                  DBlock(36, 72), DBlock(72, 144), DBlock(144, 288), DBlock(288, 288),
                  nn.Conv2d(288, 288, 4, 1, 1, bias=False), nn.LeakyReLU(0.2)]
        self.fc = None
        if fc_input is None:
            layers += [nn.Conv2d(288, 1, 4, 1, 1, bias=False), nn.Sigmoid()]
        else:
            h, w = (fc_input[0] // 32 - 1, fc_input[1] // 32 - 1)
            self.fc = nn.Linear(288 * h * w, 1)
        self.main = nn.Sequential(*layers)

    def forward(self, x):
        y = self.main(x)
        if self.fc is not None:
            y = torch.sigmoid(self.fc(torch.flatten(y, 1)))
        return y


def pattern(c, h, w):
    """The tests' deterministic input in [-1, 1] (`unit_pattern` in tests/common)."""
    ci, hi, wi = np.meshgrid(np.arange(c), np.arange(h), np.arange(w), indexing="ij")
    v = ci.astype(np.uint64) * 7919 + hi.astype(np.uint64) * 104729 + wi.astype(np.uint64) * 31337
    v = (v * np.uint64(2654435761)) % np.uint64(2 ** 32)
    x = (v >> np.uint64(24)).astype(np.float32) / np.float32(255.0)
    return torch.from_numpy(x * np.float32(2) - np.float32(1))[None]


# ---- seeded weights: the same numbers as usv_vision::weights::seeded ----
MASK = np.uint64(0xFFFFFFFFFFFFFFFF)


def fnv1a(name):
    h = 0xCBF29CE484222325
    for b in name.encode():
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def uniform(name, n):
    """n values in [0, 1): splitmix64 of (fnv1a(name) + i * golden), top 24 bits."""
    with np.errstate(over="ignore"):
        x = np.uint64(fnv1a(name)) + np.arange(n, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return (x >> np.uint64(40)).astype(np.float64) / float(1 << 24)


def seeded_value(name, shape):
    n = int(np.prod(shape)) if len(shape) else 1
    u = uniform(name, n)
    if name.endswith("running_var"):
        v = 0.5 + u
    elif name.endswith("running_mean"):
        v = 0.2 * (2 * u - 1)
    elif len(shape) == 1 and name.endswith("weight"):
        v = 0.5 + u
    elif len(shape) == 1:
        v = 0.1 * (2 * u - 1)
    else:
        fan_in = int(np.prod(shape[1:]))
        v = (2 * u - 1) * np.sqrt(3.0 / fan_in)
    return v.astype(np.float32).reshape(shape)


def seed_model(model):
    sd = model.state_dict()
    for name, t in sd.items():
        if name.endswith("num_batches_tracked"):
            continue
        t.copy_(torch.from_numpy(seeded_value(name, tuple(t.shape))))
    return model
